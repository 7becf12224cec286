"""Temporal anti-aliasing with neighbourhood clipping: the baseline every engine ships.

Karis, "High Quality Temporal Supersampling" (SIGGRAPH 2014 course; UE4) and Salvi, "An Excursion in
Temporal Supersampling" (GDC 2016): each frame one jittered sample per pixel (Halton(2,3) offsets,
:meth:`TemporalAA.next_jitter`); the previous output is reprojected (the frame's shared taps,
:meth:`tctorch.core.frame.Frame.taps`), *clipped* toward the 3x3 neighbourhood of the current samples
in YCoCg, and blended with the sample by an exponential weight ``alpha``::

    box   = [min, max] of the 3x3 current samples            (clip="minmax", Karis)
          | [mu - gamma sigma, mu + gamma sigma]             (clip="variance", Salvi)
    h'    = history clipped toward the box's centre (the segment from the centre to the history is cut
            at the box, as Playdead's clip_aabb)
    out   = lerp(h', sample, alpha);   out = sample where the history misses (disocclusion, first frame)

The clip keeps stale history (ghosts, disocclusions the depth test did not catch, changed shading)
out, at the price of some flicker; the output is the next frame's history. YCoCg is a linear map of
RGB, so blending there equals blending in RGB; it only shapes the box (luma apart from chroma).
Signals with other than 3 channels are clipped per channel as they are.

* ``TAASettings`` — alpha, clip (``"variance"``, ``"minmax"``, ``"none"``), gamma, colour space,
  the reprojection's miss tests.
* ``TemporalAA`` — a :class:`~tctorch.core.frame.TemporalTechnique`: ``update(frame, sample)``.
* ``rgb_to_ycocg`` / ``ycocg_to_rgb``, ``neighbourhood_box``, ``clip_to_box`` — the pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from ..core import window
from ..core.camera import halton_jitter
from ..core.checks import check_finite_sample, check_float, check_range, check_shape
from ..core.errors import SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.reproject import ReprojectSettings, fetch

__all__ = ["CLIP_ONLY", "CLIPS", "COLOR_SPACES", "DEFAULT_TAA_ALPHA", "DEFAULT_GAMMA", "TAASettings", "TemporalAA",
           "clip_to_box", "neighbourhood_box", "rgb_to_ycocg", "ycocg_to_rgb"]

DEFAULT_TAA_ALPHA = 0.3  # weight of the current sample: the best of benchmarks/supersample.py's sweep (its small
#                         images move fast in pixels); engines at full HD use 0.04-0.1 (Karis 2014)
DEFAULT_GAMMA = 1.0  # variance box half-width in standard deviations (Salvi 2016 suggests 0.75-1.25)
CLIPS = ("variance", "minmax", "none")
COLOR_SPACES = ("ycocg", "rgb")
BOX_EPS = 1e-7  # added to the box half-extent: a flat neighbourhood (extent 0) clips to its value, no 0/0

# The default history test: only the image border. As in Karis's TAA the clip, not a depth test, rejects
# stale history: the jittered samples of a still view sit up to a pixel apart, so per-pixel depth, id
# and normal tests at the identity taps refuse history on every slope and silhouette (the core's tests
# stay available through ``reproject``).
CLIP_ONLY = ReprojectSettings(depth=False, normal=False, object_id=False, background=False)

_RGB_TO_YCOCG = ((0.25, 0.5, 0.25), (0.5, 0.0, -0.5), (-0.25, 0.5, -0.25))
_YCOCG_TO_RGB = ((1.0, 1.0, -1.0), (1.0, 0.0, 1.0), (1.0, -1.0, -1.0))


def _mix(x: torch.Tensor, m) -> torch.Tensor:
    mat = torch.tensor(m, dtype=x.dtype, device=x.device)
    return torch.einsum("ij,bjhw->bihw", mat, x)


def rgb_to_ycocg(x: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` linear RGB -> YCoCg (Y in the RGB units, Co/Cg signed), same dtype."""
    check_float(x, "x")
    check_shape(x, ["B", 3, "H", "W"], "x")
    return _mix(x, _RGB_TO_YCOCG)


def ycocg_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`rgb_to_ycocg` (exact in real arithmetic)."""
    check_float(x, "x")
    check_shape(x, ["B", 3, "H", "W"], "x")
    return _mix(x, _YCOCG_TO_RGB)


def neighbourhood_box(x: torch.Tensor, clip: str = "variance", gamma: float = DEFAULT_GAMMA):
    """``(lo, hi)``, each ``(B, C, H, W)``: the per-channel box of the 3x3 neighbourhood of every pixel.

    ``x`` ``(B, C, H, W)`` float (any units); the image edge repeats its border pixels. ``"minmax"``:
    the neighbourhood's minimum and maximum; ``"variance"``: its mean +- ``gamma`` standard
    deviations (population, over the 9 pixels).
    """
    if clip not in ("variance", "minmax"):
        raise SettingsError(f"clip: expected 'variance' or 'minmax', got {clip!r}")
    if clip == "minmax":  # the window clipped at the border has the replicated edge's minimum and maximum
        return window.min_filter(x, 1), window.max_filter(x, 1)
    h, w = x.shape[-2:]
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    # the nine neighbours as shifted views of the padded image, summed in place (a 9-wide reduction over an
    # unfolded copy, torch.var_mean's, is ~10x slower); two passes: E[x^2] - mu^2 cancels on flat regions
    shifts = [p[..., dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)]
    mu = shifts[0].clone()
    for s in shifts[1:]:
        mu.add_(s)
    mu.div_(9.0)
    var = torch.zeros_like(mu)
    for s in shifts:
        var.add_((s - mu).square_())
    sigma = var.div_(9.0).sqrt_()
    return mu - gamma * sigma, mu + gamma * sigma


def clip_to_box(history: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``history`` moved along the segment toward the box centre until it lies in ``[lo, hi]``.

    All ``(B, C, H, W)`` float; a history inside the box is returned unchanged. The channels move
    together (one scale per pixel), so the hue of a clipped colour stays on the segment.
    """
    centre = 0.5 * (lo + hi)
    extent = 0.5 * (hi - lo) + BOX_EPS
    offset = history - centre
    scale = (offset.abs() / extent).amax(1, keepdim=True)  # > 1: outside the box
    return torch.where(scale > 1.0, centre + offset / scale.clamp_min(1.0), history)


@dataclass(frozen=True)
class TAASettings:
    """Temporal anti-aliasing with neighbourhood clipping (Karis 2014; Salvi 2016)."""

    alpha: float = DEFAULT_TAA_ALPHA  # weight of the current sample in (0, 1]
    clip: str = "variance"  # "variance" (mean +- gamma sigma), "minmax" (3x3 AABB) or "none" (plain reprojection)
    gamma: float = DEFAULT_GAMMA  # half-width of the variance box, standard deviations
    color_space: str = "ycocg"  # the space the box is built in: "ycocg" (3-channel signals) or "rgb"
    reproject: ReprojectSettings = field(default_factory=lambda: CLIP_ONLY)  # the history's miss tests

    def __post_init__(self):
        check_range(self.alpha, "alpha", 0.0, 1.0, lo_open=True)
        if self.clip not in CLIPS:
            raise SettingsError(f"clip: expected one of {CLIPS}, got {self.clip!r}")
        check_range(self.gamma, "gamma", 0.0, lo_open=True)
        if self.color_space not in COLOR_SPACES:
            raise SettingsError(f"color_space: expected one of {COLOR_SPACES}, got {self.color_space!r}")
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")


class TemporalAA(TemporalTechnique):
    """Temporal anti-aliasing (module notes): ``update(frame, sample) -> (B, C, H, W)`` output.

    Render each frame with :meth:`next_jitter` (pixels; the G-buffer's motion stays jitter-free,
    as the conventions say), shade one sample per pixel and call :meth:`update`. The history is the
    last output, kept at the first frame's shape until :meth:`reset`.
    """

    settings_class = TAASettings

    def __init__(self, settings: TAASettings | None = None, **overrides):
        super().__init__(settings, **overrides)
        self._output: torch.Tensor | None = None
        self._jitter_index = 0
        self.last_valid: torch.Tensor | None = None

    def next_jitter(self) -> tuple[float, float]:
        """The sub-pixel offset (pixels, Halton(2,3)) to render the next frame with."""
        return halton_jitter(self._jitter_index)

    def reset(self) -> None:
        """Forget the history and restart the jitter sequence; the next frame may have a new shape."""
        super().reset()
        self._jitter_index = 0

    def _reset_history(self) -> None:
        self.last_valid = None

    def _release_shape(self) -> None:
        self._output = None  # the history (of the old shape), dropped at this frame anyway

    def update(self, frame: Frame, sample: torch.Tensor) -> torch.Tensor:
        """Blend this frame's ``sample`` ``(B, C, H, W)`` (float, any units) into the clipped history.

        Returns a new ``(B, C, H, W)`` tensor of ``sample``'s dtype; :attr:`last_valid` holds the
        ``(B, 1, H, W)`` history hits (all False at a frame without history).
        """
        return super().update(frame, sample)  # the base class checks, then calls _step

    def _check_inputs(self, frame: Frame, sample: torch.Tensor) -> None:
        check_float(sample, "sample")
        b, h, w = frame.shape
        check_shape(sample, [b, "C", h, w], "sample")
        check_finite_sample(sample, "TemporalAA")
        if self._output is not None and sample.shape != self._output.shape:
            raise ShapeError(f"TemporalAA: expected a sample of shape {tuple(self._output.shape)} like the earlier "
                             f"frames, got {tuple(sample.shape)}; call reset() before a frame of another shape")

    def _step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor) -> torch.Tensor:
        s = self.settings
        self._jitter_index += 1
        if previous is None:
            out = sample.clone()
            self.last_valid = torch.zeros(frame.shape[0], 1, *frame.shape[1:], dtype=torch.bool, device=sample.device)
        else:
            taps = frame.taps(s.reproject)
            history = fetch(self._output, taps)
            if s.clip != "none":
                ycocg = s.color_space == "ycocg" and sample.shape[1] == 3
                cur = rgb_to_ycocg(sample) if ycocg else sample
                hist = rgb_to_ycocg(history) if ycocg else history
                lo, hi = neighbourhood_box(cur, s.clip, s.gamma)
                hist = clip_to_box(hist, lo, hi)
                history = ycocg_to_rgb(hist) if ycocg else hist
            out = torch.where(taps.valid, torch.lerp(history, sample, s.alpha), sample)
            self.last_valid = taps.valid
        self._output = out
        return out
