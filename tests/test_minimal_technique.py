"""docs/minimal_technique.py: the smallest technique on the frame protocol works as the protocol promises."""

import importlib.util
import inspect
import sys
from pathlib import Path

import pytest
import torch

from tctorch import GBuffer
from tctorch.core.errors import StaleInputError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings

PATH = Path(__file__).resolve().parents[1] / "docs" / "minimal_technique.py"
TESTS = ReprojectSettings(depth=False, normal=False, object_id=False)


@pytest.fixture(scope="module")
def mod():
    spec = importlib.util.spec_from_file_location("minimal_technique", PATH)
    m = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = m  # dataclasses look their module up
    spec.loader.exec_module(m)
    return m


def _gb(h=4, w=6, dx=0.0):
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = dx
    return GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)


def test_main_runs_and_prints(mod, capsys):
    mod.main()
    out = capsys.readouterr().out.splitlines()
    assert out == ["frame 0: max change 0.0, history hits 0 of 24 px",
                   "frame 1: max change 0.0, history hits 20 of 24 px",
                   "frame 2: max change 0.0, history hits 20 of 24 px"]


def test_class_is_small(mod):
    assert len(inspect.getsource(mod.TemporalChange).splitlines()) < 100


def test_change_cut_skip_and_stale_input(mod):
    t = mod.TemporalChange(reproject=TESTS)
    s = FrameStream()
    x = torch.rand(1, 3, 4, 6)
    assert t.update(s.next(_gb()), x).abs().max() == 0  # first frame: no history
    got = t.update(s.next(_gb()), x + 0.25)  # static frame, the signal rose by 0.25
    assert torch.allclose(got, torch.full_like(x, 0.25))
    assert t.update(s.next(_gb(), cut=True), x + 1).abs().max() == 0  # a cut: history dropped
    s.next(_gb())  # a frame the technique skipped
    assert t.update(s.next(_gb()), x).abs().max() == 0  # its history is not this frame's previous
    gb = _gb()
    f = s.next(gb)
    gb.motion.add_(1.0)  # the caller changed a layer the frame holds
    with pytest.raises(StaleInputError):
        t.update(f, x)


def test_shares_taps_with_the_frame(mod):
    t = mod.TemporalChange(reproject=TESTS)
    s = FrameStream()
    t.update(s.next(_gb()), torch.rand(1, 1, 4, 6))
    f = s.next(_gb(dx=-1.0))
    t.update(f, torch.rand(1, 1, 4, 6))
    assert f.taps(ReprojectSettings(depth=False, normal=False, object_id=False)) is f.taps(TESTS)
    assert int(f.taps(TESTS).valid.sum()) == 20


def test_bad_input(mod):
    t = mod.TemporalChange()
    with pytest.raises(TypeError):
        t.update(_gb(), torch.rand(1, 1, 4, 6))  # a G-buffer is not a frame
    with pytest.raises(ValueError):
        mod.TemporalChange(unknown=1)
    with pytest.raises(ValueError):
        t.update(FrameStream().next(_gb()), torch.rand(1, 1, 3, 6))  # wrong size
