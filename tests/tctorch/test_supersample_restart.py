"""``SupersampleSettings.signal_restart``: a change the signal bound detects caps the entry's history length at
``1 / a - 1``, so the samples after it average as a running mean instead of letting the rest of the change in at
the minimum alpha. The compiled update gives the torch path's bits; held still, a dimmed light gets in faster."""

from __future__ import annotations

import pytest
import torch
from test_supersample_fresh import frames, moving, still

from tctorch.core import kernels
from tctorch.core.errors import SettingsError
from tctorch.core.frame import FrameStream
from tctorch.techniques.supersample import AmortizedSupersampler, SupersampleSettings

STEP = 0.8  # the shading's scale after the step (a light dimmed)


def run(fr, compiled: bool, step_at: int | None = None, **settings):
    """Outputs and buffers of ``fr`` (``frames``'s tuples, the fresh masks given) with ``settings``; the samples
    scaled by STEP from frame ``step_at`` on."""
    ss = AmortizedSupersampler(SupersampleSettings(**settings))
    stream = FrameStream()
    outs, bufs = [], []
    was = kernels.set_enabled(compiled)
    try:
        for t, (gb, c, s, fresh) in enumerate(fr):
            k = STEP if step_at is not None and t >= step_at else 1.0
            outs.append(ss.update(stream.next(gb, c), s * k, fresh))
            bufs.append(ss._buf.clone())
    finally:
        kernels.set_enabled(was)
    return outs, bufs


@pytest.mark.parametrize("keep", [1.0, 0.25, 0.0])
@pytest.mark.parametrize("case", ["moving", "still, a light dimmed"])
def test_compiled_is_the_torch_path(isa, case, keep):
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    fr = frames(moving, 20, seed=2) if case == "moving" else frames(still, 32, seed=3, speed=0.0)
    step_at = 14 if case == "moving" else 20
    kw = dict(signal_restart=True, signal_tolerance=0.05, signal_radius=1, signal_restart_keep=keep)
    a, abuf = run(fr, True, step_at, **kw)
    b, bbuf = run(fr, False, step_at, **kw)
    for x, y in zip(a + abuf, b + bbuf, strict=True):
        assert torch.equal(x, y)
    plain, plain_buf = run(fr, True, step_at, signal_restart=False, signal_tolerance=0.05, signal_radius=1)
    c = fr[0][2].shape[1]
    assert not torch.equal(abuf[-1][2 * c], plain_buf[-1][2 * c])  # some lengths were capped (the test can fail)
    if keep < 1.0:  # a smaller fraction kept caps more (the test can fail)
        full, full_buf = run(fr, True, step_at, **{**kw, "signal_restart_keep": 1.0})
        assert not torch.equal(abuf[-1][2 * c], full_buf[-1][2 * c])


def test_a_dimmed_light_gets_in_faster():
    """Held still, every pixel fresh, the shading x 0.8 from frame 16: with the restart the output's bias against
    frames dimmed from the start (its mean over the image: what is left of the change, the noise averaged out)
    falls faster (measured: 0.0235 against 0.0283 at frame 44, tau_eps 0.05), and faster again keeping a quarter
    of the restart's cap (0.0199; summed over frames 36-47 0.261 against 0.307, deterministic); before the step
    all are the same."""
    fr = frames(still, 48, seed=4, speed=0.0)
    fr = [(gb, c, s, torch.ones_like(f)) for gb, c, s, f in fr]
    # dimmed from the start: what the history should reach
    want, _ = run(fr, True, 0, signal_restart=False, signal_tolerance=0.05, signal_radius=1)
    on, _ = run(fr, True, 16, signal_restart=True, signal_tolerance=0.05, signal_radius=1, signal_restart_keep=1.0)
    off, _ = run(fr, True, 16, signal_restart=False, signal_tolerance=0.05, signal_radius=1)
    less, _ = run(fr, True, 16, signal_restart=True, signal_tolerance=0.05, signal_radius=1, signal_restart_keep=0.25)
    assert torch.equal(on[15], off[15]) and torch.equal(less[15], off[15])  # nothing changed before the step

    def bias(outs):
        return sum(float((outs[t] - want[t]).mean()) for t in range(36, 48))

    assert 0.0 < bias(on) < 0.9 * bias(off), (bias(on), bias(off))
    assert 0.0 <= bias(less) < 0.9 * bias(on), (bias(less), bias(on))  # keeping less of the history: faster still


def test_setting_is_checked():
    assert SupersampleSettings().signal_restart  # the default since benchmarks/supersample.py's lighting_step
    with pytest.raises(SettingsError, match="signal_restart"):
        SupersampleSettings(signal_restart=1)
    for bad in (-0.1, 1.5, float("nan"), "0.5"):
        with pytest.raises(SettingsError, match="signal_restart_keep"):
            SupersampleSettings(signal_restart_keep=bad)
