"""The smallest temporal technique on the frame protocol: per-pixel temporal change of a signal.

``TemporalChange`` reprojects last frame's signal through the frame's shared taps and returns how
much each pixel changed, ``|sample - previous|`` (0 where the history misses): the "temporal
gradient" that A-SVGF-style filters use to shorten their history where the shading changed.
It is written only against the protocol (``tctorch.core.frame``): no previous G-buffer, camera
or cut bookkeeping of its own. Run it: ``python docs/minimal_technique.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from tctorch import GBuffer
from tctorch.core.checks import check_float, check_shape
from tctorch.core.frame import Frame, FrameStream, TemporalTechnique
from tctorch.core.reproject import ReprojectSettings, fetch


@dataclass(frozen=True)
class TemporalChangeSettings:
    """Which cache-miss tests decide where the previous signal is valid."""

    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # the core's miss tests


class TemporalChange(TemporalTechnique):
    """``update(frame, sample)``: ``(B, C, H, W)`` float ``|sample - reprojected previous sample|``, 0 at misses.

    ``sample`` is this frame's ``(B, C, H, W)`` float signal (any units); the result has its units.
    """

    settings_class = TemporalChangeSettings

    def _reset_history(self) -> None:
        self._signal: torch.Tensor | None = None

    def _step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor) -> torch.Tensor:
        check_float(sample, "sample")
        b, h, w = frame.shape
        check_shape(sample, [b, "C", h, w], "sample")
        change = torch.zeros_like(sample)
        if previous is not None:
            taps = frame.taps(self.settings.reproject)  # shared with every technique of this frame
            old = fetch(self._signal, taps)
            change = torch.where(taps.valid, (sample - old).abs(), change)
        self._signal = sample
        return change


def main() -> None:
    """Three frames of a 4x6 image panning right by one pixel: the change is 0 where the history hits."""
    h, w = 4, 6
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w)
    tests = ReprojectSettings(depth=False, normal=False, object_id=False)  # the toy G-buffer has no depth
    stream, tech = FrameStream(), TemporalChange(reproject=tests)
    for k in range(3):
        motion = torch.zeros(1, 2, h, w)
        motion[:, 0] = -1.0 if k else 0.0  # the content moves 1 px right per frame
        gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)
        frame = stream.next(gb)
        change = tech.update(frame, ramp - k)  # the ramp moved right with the motion: nothing changed
        taps = frame.taps(tests)  # equal settings: the very taps the technique used (memoized)
        hits = 0 if taps is None else int(taps.valid.sum())
        print(f"frame {k}: max change {float(change.max()):.1f}, history hits {hits} of {h * w} px")


if __name__ == "__main__":
    main()
