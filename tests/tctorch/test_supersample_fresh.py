"""``AmortizedSupersampler.update(frame, sample, fresh)``: a sample that repeats an earlier estimate (a cache's
mean, where the pipeline did not shade) is no new observation: the current buffer keeps its reconstruction
there (alpha 0), and the pipeline hands the supersampler its samples themselves (``SAMPLE``, ``FRESH``)."""

from __future__ import annotations

import pytest
import torch

from tctorch.core import kernels
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.pipeline import CACHED, FRESH, SAMPLE, FramePipeline
from tctorch.techniques.supersample import SCHEDULE, AmortizedSupersampler, subpixel_jitter
from tctorch.utils.shading import checker

from analytic import camera_at, default_scene

W, H = 40, 30


def shade(gb):
    return checker(gb.position.double(), 3.0, hit=gb.hit)


def moving(t):
    return camera_at((0.04 * t, -0.5, 0.0), (0.0, 0.5, 6.0), W, H)


def still(t):
    return camera_at((0.0, -0.5, 0.0), (0.0, 0.5, 6.0), W, H)


def frames(cam_at, n, seed=0, speed=0.05):
    """``[(gbuffer, camera, sample, fresh)]`` rendered with the supersampler's schedule, the scene's objects
    moving at ``speed``; ``fresh`` a random mask (about a third of the pixels not fresh)."""
    scene = default_scene(moving=speed > 0)
    g = torch.Generator().manual_seed(seed)
    out = []
    for t in range(n):
        c = cam_at(t).with_jitter(subpixel_jitter(t, 1.0))
        gb = scene.render(c, speed * t, prev=(cam_at(t - 1), speed * max(t - 1, 0)), dtype=torch.float64)
        out.append((gb, c, shade(gb), torch.rand(1, 1, H, W, generator=g) < 0.67))
    return out


def run(fr, use_fresh, compiled=True, capture=None):
    ss = AmortizedSupersampler()
    stream = FrameStream()
    outs, bufs = [], []
    was = kernels.set_enabled(compiled)
    try:
        for t, (gb, c, s, fresh) in enumerate(fr):
            if capture is not None:
                capture(ss, t)
            outs.append(ss.update(stream.next(gb, c), s, fresh if use_fresh else None))
            bufs.append(ss._buf.clone())
    finally:
        kernels.set_enabled(was)
    return outs, bufs


@pytest.mark.parametrize("compiled", [False, True])
def test_fresh_everywhere_is_the_plain_update(compiled):
    fr = frames(moving, 6)
    fr_all = [(gb, c, s, torch.ones_like(f)) for gb, c, s, f in fr]
    want, want_buf = run(fr, False, compiled)
    got, got_buf = run(fr_all, True, compiled)
    for a, b in zip(got + got_buf, want + want_buf, strict=True):
        assert torch.equal(a, b)


def test_compiled_equals_torch_with_a_fresh_mask(isa):
    fr = frames(moving, 8, seed=1)
    a, abuf = run(fr, True, compiled=True)
    b, bbuf = run(fr, True, compiled=False)
    for x, y in zip(a + abuf, b + bbuf, strict=True):
        assert torch.equal(x, y)
    plain, _ = run(fr, False)
    assert not torch.equal(a[-1], plain[-1])  # the mask changes the result (the test can fail)


@pytest.mark.parametrize("cam_at", [moving, still])
def test_kept_pixels_take_their_reconstruction(cam_at, monkeypatch):
    """Where the reconstruction at the sample hits and the pixel is not fresh, the current buffer's entry is that
    reconstruction's values, second moments and history length (not incremented); every fresh pixel's entry has
    its length incremented (up to the cap) from the reconstruction's, or 1 at a miss."""
    fr = frames(cam_at, 9, seed=2)
    seen = {}
    real = AmortizedSupersampler._reconstruct

    def spy(self, targets, buffers, channels, allowed, free=None, new_valid=False):
        f, v = real(self, targets, buffers, channels, allowed, free, new_valid)
        if len(targets) == 1:
            seen["fields"], seen["valid"] = f.clone(), v.clone()
        return f, v

    monkeypatch.setattr(AmortizedSupersampler, "_reconstruct", spy)
    ss, stream = AmortizedSupersampler(), FrameStream()
    kept_total = 0
    for t, (gb, cam, s, fresh) in enumerate(fr):
        c = s.shape[1]
        ss.update(stream.next(gb, cam), s, fresh)
        k = SCHEDULE[t % 4]
        entry = ss._buf[:2 * c + 1, :, k]  # (2C+1, B, H, W)
        fields, valid = seen["fields"][:, :, 0], seen["valid"][:, :1]
        kept = (valid & ~fresh)[:, 0]
        kept_total += int(kept.sum())
        assert torch.equal(entry[:, kept], fields[:, kept])
        new = fresh[:, 0]
        length = entry[2 * c]
        want = torch.where(valid[:, 0], (fields[2 * c] + 1).clamp_max(ss._acc_settings.max_length), 1.0)
        assert torch.equal(length[new], want[new])
    assert kept_total > 1000


def test_held_still_unfresh_frames_change_nothing():
    """A still view whose buffers are filled (every displacement 0): on frames with no fresh surface pixel every
    entry keeps its values, moments and length bit for bit (the reconstruction at a sample's quadrant is that
    quadrant's own entry), and the output stays within float32 rounding (the buffer read directly, not
    reconstructed, changes with the schedule, and with it the order of the sum)."""
    fr = frames(still, 16, seed=3, speed=0.0)
    unfresh = [(gb, c, s, torch.ones_like(f) if t < 8 else ~gb.hit) for t, (gb, c, s, f) in enumerate(fr)]
    outs, bufs = run(unfresh, True)
    c = fr[0][2].shape[1]
    for t in range(9, 16):
        assert torch.equal(bufs[t][:2 * c + 1], bufs[8][:2 * c + 1])
        torch.testing.assert_close(outs[t], outs[8], rtol=0.0, atol=2.5e-7)
    # the same frames as fresh samples move the entries (the test can fail)
    plain, plain_bufs = run(fr, False)
    assert not torch.equal(plain_bufs[12][:2 * c + 1], plain_bufs[8][:2 * c + 1])
    assert float((plain[12] - plain[8]).abs().max()) > 1e-3


def test_still_buffer_flags_follow_the_displacements():
    """The compiled reconstruction skips the motion scan of the buffers flagged still (every displacement +0):
    the flags are set by a still view's updates, and voided by a chain step or any other write to the
    displacements, so that a still view then a moving one give the torch path's bits frame by frame."""
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    fr = frames(still, 7, seed=4, speed=0.0) + frames(moving, 12, seed=5)[7:]
    flags = []
    outs, _ = run(fr, True, capture=lambda ss, t: flags.append(None if ss._still_buffers() is None
                                                                 else ss._still_buffers().tolist()))
    want, _ = run(fr, True, compiled=False)
    for t, (a, b) in enumerate(zip(outs, want)):
        assert torch.equal(a, b), t
    assert flags[6] == [True] * 4  # held still: every buffer updated (zeroed) since the first frame
    assert flags[8] is not None and sum(flags[8]) == 1  # a chain step voids all but the buffer updated after it
    ss = AmortizedSupersampler()
    stream = FrameStream()
    for gb, c, s, f in fr[:6]:
        ss.update(stream.next(gb, c), s, f)
    assert ss._still_buffers() is not None
    ss._disp[0, 1, 0, 3, 4] = 0.75  # any other write: no flag holds
    assert ss._still_buffers() is None


def test_fresh_bad_input():
    (gb, c, s, fresh), = frames(moving, 1)
    ss = AmortizedSupersampler()
    frame = FrameStream().next(gb, c)
    with pytest.raises(DTypeError, match="fresh"):
        ss.update(frame, s, fresh.float())
    with pytest.raises(ShapeError, match="fresh"):
        ss.update(frame, s, fresh[..., :-1])
    with pytest.raises(ShapeError, match="fresh"):
        ss.update(frame, s, fresh.expand(1, 3, H, W))
    assert ss.frames == 0 and ss.buffers is None  # rejected calls change nothing


def test_pipeline_hands_over_the_samples_and_the_fresh_mask():
    """``SAMPLE`` is the caller's sample where the shade mask shaded and the cache's output elsewhere (0 at
    background), ``FRESH`` the shade mask with the background; the supersampler run by hand on them gives the
    pipeline's result. ``CACHED`` stays the cache's output."""
    scene = default_scene(moving=False)
    acc = AccumulateSettings(alpha=0.1, max_length=4.0)
    pipe = FramePipeline({"supersample": AmortizedSupersampler()}, cache=ReprojectionCache(accumulate=acc),
                         refresh_fraction=1 / 8)
    by_hand, stream = AmortizedSupersampler(), FrameStream()
    g = torch.Generator().manual_seed(0)
    cam0 = still(0)
    unshaded = 0
    for _ in range(14):
        cam = cam0.with_jitter(by_hand.next_jitter())
        gb = scene.render(cam, 0.0, prev=(cam0, 0.0))
        mask = pipe.begin(gb, cam)
        out = torch.zeros(1, 3, H, W)
        pipe.shade(lambda rows, pix: 0.5 + 0.001 * torch.randn(pix.shape[0], 3, generator=g), out)
        sample = out.clone()
        res = pipe.finish(out, {"supersample": (SAMPLE, FRESH)})
        fresh = mask | ~gb.hit
        want_sample = torch.where(fresh, torch.where(gb.hit, sample, 0.0), res["cache"])
        want = by_hand.update(stream.next(gb, cam), want_sample, fresh)
        assert torch.equal(res["supersample"], want)
        unshaded += int((~fresh).sum())
    assert unshaded > 0  # converged pixels were left out (the test reads the cache's output there)
    with pytest.raises(SettingsError, match="no cache"):
        p2 = FramePipeline({"supersample": AmortizedSupersampler()})
        p2.begin(gb, cam)
        p2.finish(None, {"supersample": (SAMPLE, FRESH)})
    assert repr(CACHED) == "CACHED" and repr(SAMPLE) == "SAMPLE" and repr(FRESH) == "FRESH"
