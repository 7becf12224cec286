"""A cut (``FrameStream.next(..., cut=True)``) starts every technique afresh, as ``reset()`` does: the frame
after it may have another size; a frame that continues the history may not."""

from __future__ import annotations

import pytest
import torch

from tctorch import FrameStream, ReprojectionCache
from tctorch.core.errors import ShapeError
from tctorch.pipeline import FramePipeline
from tctorch.techniques.supersample import AmortizedSupersampler
from tctorch.techniques.taa import TemporalAA
from tctorch.techniques.tssao import TemporalSSAO

from analytic import camera_at, default_scene


def _frame(w: int, h: int, t: float = 0.0):
    cam = camera_at((0.0, -1.0, 0.0), (0.0, 0.5, 8.0), w, h)
    return default_scene().render(cam, t, prev=(cam, max(t - 0.1, 0.0))), cam


TECHNIQUES = {
    "cache": (ReprojectionCache, True),
    "taa": (TemporalAA, True),
    "tssao": (lambda: TemporalSSAO(samples=4), False),
    "supersampler": (AmortizedSupersampler, True),
}


@pytest.mark.parametrize("name", sorted(TECHNIQUES))
def test_a_cut_may_change_the_size(name):
    make, takes_sample = TECHNIQUES[name]
    tech, stream = make(), FrameStream()
    g = torch.Generator().manual_seed(0)

    def run(gb, cam, cut=False):
        frame = stream.next(gb, cam, cut=cut)
        args = (torch.rand(gb.shape[0], 3, *gb.shape[1:], generator=g),) if takes_sample else ()
        return tech.update(frame, *args)

    for t in (0.0, 0.1):
        out = run(*_frame(16, 12, t))
    assert out.shape[-2:] == (12, 16)
    gb, cam = _frame(10, 7, 0.2)
    with pytest.raises(ShapeError):  # the history continues: its size stays
        run(gb, cam)
    state = torch.get_rng_state()
    sample = torch.rand(1, 3, 7, 10, generator=g)
    out = tech.update(stream.next(gb, cam, cut=True), *((sample,) if takes_sample else ()))
    assert out.shape[-2:] == (7, 10) and torch.isfinite(out).all()
    # what a technique that never saw the old size makes of the same frame (the jitter schedule aside)
    fresh = make()
    if hasattr(tech, "_jitter_index"):
        fresh._jitter_index = tech._jitter_index - 1
    torch.set_rng_state(state)
    assert torch.equal(out, fresh.update(FrameStream().next(gb, cam), *((sample,) if takes_sample else ())))
    gb2, cam2 = _frame(10, 7, 0.3)
    out = run(gb2, cam2)  # and the history of the new size continues
    assert out.shape[-2:] == (7, 10) and torch.isfinite(out).all()


def test_pipeline_cut_may_change_the_size():
    pipe = FramePipeline({"ao": TemporalSSAO(samples=4)}, cache=ReprojectionCache())
    for t in (0.0, 0.1):
        gb, cam = _frame(16, 12, t)
        pipe.begin(gb, cam)
        out = pipe.finish(torch.rand(1, 3, 12, 16))
    gb, cam = _frame(10, 7, 0.2)
    mask = pipe.begin(gb, cam, cut=True)
    assert mask.shape[-2:] == (7, 10)
    out = pipe.finish(torch.rand(1, 3, 7, 10))
    assert out["cache"].shape[-2:] == (7, 10) and out["ao"].shape[-2:] == (7, 10)
