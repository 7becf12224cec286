"""Amortized sampling: exponential smoothing over reprojected history, moments, alpha bounds.

API summary (images ``(B, C, H, W)``; per-pixel scalars ``(B, 1, H, W)``; dtype/device follow the
inputs):

* ``equivalent_samples(alpha) = (2 - alpha) / alpha`` — iid samples an EMA is worth (N_alpha).
* ``ema(history, sample, alpha, valid=None, out=None)`` — ``lerp(history, sample, alpha)``, the
  sample itself at misses; differentiable w.r.t. all three.
* ``history_alpha(length, alpha_min)`` — ``max(alpha_min, 1 / length)``.
* ``history_length(previous, valid, max_length)`` — ``min(previous + 1, max_length)`` at hits, 1 at misses.
* ``AccumulateSettings`` — alpha, history length (start-up running mean, reset on a miss), cap,
  moments, blur and signal-change alpha bounds.
* ``Accumulation(mean, second_moment, length, weight_sq, alpha)`` — one frame's accumulated state;
  ``.variance()`` (unbiased, per pixel) and ``.standard_error()``.
* ``accumulate(sample, history, valid, settings=None, motion=None, alpha=None) -> Accumulation``
  — one step of the functional core (``history`` already reprojected, e.g. by
  ``reproject_accumulation``; ``None`` on the first frame).
* ``reproject_accumulation(state, taps) -> Accumulation`` — every history field through one
  :class:`tctorch.core.reproject.ReprojectionTaps` (one packed fetch).
* ``resampling_error(mean, motion)`` — the error one more bilinear resampling adds (second order).
* Alpha bounds: ``blur_weight(motion)``, ``blur_variance(v, alpha, base_variance)`` (Yang et al.
  2009), ``simulate_blur_variance(velocity, alpha, ...)`` and ``blur_variance_table(...)`` (the
  numerical tabulation), ``alpha_blur_bound(motion, tolerance, base_variance)``,
  ``signal_residual(sample, history, valid, radius)``, ``alpha_signal_bound(...)``.
* ``Accumulator(nn.Module)`` — holds ``AccumulateSettings``; ``forward == accumulate``.
* ``refresh_mask(shape, index, fraction, device)`` — the periodic refresh of a converged history's
  pixels (every pixel once per ``ceil(1 / fraction)`` frames; ``tctorch.pipeline``'s converged-pixel
  skip and ``PixelCorrectShadows``' settled-pixel skip).

The stateful path over frames (preallocated history, moments, the fused compiled step) is
:class:`tctorch.core.cache.ReprojectionCache`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import window
from .checks import (
    check_bool,
    check_dtype,
    check_float,
    check_int,
    check_range,
    check_same_device,
    check_shape,
    resolve_settings,
)
from .errors import DTypeError, SettingsError, ShapeError
from .gbuffer import GBuffer
from .reproject import ReprojectionTaps, ReprojectSettings, fetch, reprojection_taps

__all__ = [
    "DEFAULT_ALPHA", "HISTORY_LENGTH_MAX", "SIGNAL_BLUR_RADIUS", "BLUR_SIM_WEIGHT_CUTOFF", "BLUR_SIM_MAX_FRAMES",
    "equivalent_samples", "ema", "history_alpha", "history_length", "AccumulateSettings", "DEFAULT_ACCUMULATE",
    "Accumulation",
    "VARIANCE_DENOM_MIN", "LENGTH_CAP_SLACK", "blur_weight", "resampling_error", "blur_variance", "alpha_blur_bound",
    "simulate_blur_variance", "blur_variance_table", "signal_residual", "alpha_signal_bound", "accumulate",
    "reproject_accumulation", "Accumulator", "DEFAULT_REFRESH_FRACTION", "REFRESH_HASH", "refresh_mask",
    "refresh_phase",
]

# ------------------------------------------------------------------------------------ constants
DEFAULT_ALPHA = 0.1  # weight of the current sample (N_alpha = 19); Yang et al. 2009 use 0.1-0.2
HISTORY_LENGTH_MAX = 256.0  # cap of n (Q2RTX); past 1 / alpha it only informs convergence filters
SIGNAL_BLUR_RADIUS = 2  # 5x5 box over the residual: removes aliasing/noise before the tau_eps test
BLUR_SIM_WEIGHT_CUTOFF = 1e-7  # the blur simulation stops when a(1-a)^k falls below this
BLUR_SIM_MAX_FRAMES = 20000  # hard cap on simulated resamplings (a tiny alpha)


def equivalent_samples(alpha):
    """``N_alpha = (2 - alpha) / alpha``: the iid samples whose mean has the EMA's steady variance.

    ``alpha`` is a float or a tensor in (0, 1].

    >>> equivalent_samples(0.1)
    19.0
    """
    if isinstance(alpha, torch.Tensor):
        return 2.0 / alpha - 1.0
    a = check_range(alpha, "alpha", 0.0, 1.0, lo_open=True)
    return 2.0 / a - 1.0


def ema(history: torch.Tensor, sample: torch.Tensor, alpha, valid: torch.Tensor | None = None,
        out: torch.Tensor | None = None) -> torch.Tensor:
    """Exponential smoothing ``f = alpha * sample + (1 - alpha) * history`` (``torch.lerp``).

    Args:
        history: ``(B, C, H, W)`` float, the reprojected history (any units).
        sample: ``(B, C, H, W)`` float, this frame's sample, same units.
        alpha: float or tensor broadcastable to ``(B, 1, H, W)`` in [0, 1], weight of the sample.
        valid: optional ``(B, 1, H, W)`` bool; where False the result is ``sample`` (a miss),
            whatever ``history`` holds there (NaN included).
        out: optional result buffer (may be ``history`` itself).
    Returns:
        ``(B, C, H, W)``, the smoothed value. Differentiable w.r.t. history, sample and alpha.

    >>> ema(torch.zeros(1, 1, 1, 2), torch.ones(1, 1, 1, 2), 0.25).tolist()
    [[[[0.25, 0.25]]]]
    """
    check_float(history, "history")
    check_float(sample, "sample")
    d = check_shape(sample, ["B", "C", "H", "W"], "sample")
    check_shape(history, [d["B"], d["C"], d["H"], d["W"]], "history")
    if isinstance(alpha, torch.Tensor):
        check_float(alpha, "alpha")
        w = alpha.to(sample.dtype)
    else:
        check_range(alpha, "alpha", 0.0, 1.0)
        w = float(alpha)
    if valid is not None:
        check_dtype(valid, [torch.bool], "valid")
        check_shape(valid, [d["B"], 1, d["H"], d["W"]], "valid")
        if isinstance(w, float):
            w = torch.full((), w, dtype=sample.dtype, device=sample.device)
        w = torch.where(valid, w, 1.0)
        history = torch.where(valid, history, sample)  # NaN/Inf at misses never enter
    if out is not None:
        return torch.lerp(history, sample, w, out=out)
    return torch.lerp(history, sample, w)


def history_alpha(length: torch.Tensor, alpha_min):
    """``max(alpha_min, 1 / length)``: the start-up running mean turning into the EMA (SVGF).

    ``length`` ``(B, 1, H, W)`` float >= 1 samples; ``alpha_min`` float or tensor.

    >>> history_alpha(torch.tensor([1.0, 4.0, 100.0]), 0.1).tolist()
    [1.0, 0.25, 0.10000000149011612]
    """
    inv = 1.0 / length.clamp_min(1.0)
    if isinstance(alpha_min, torch.Tensor):
        return torch.maximum(inv, alpha_min.to(inv.dtype))
    return inv.clamp_min(float(alpha_min))


def history_length(previous: torch.Tensor, valid: torch.Tensor, max_length: float = HISTORY_LENGTH_MAX) -> torch.Tensor:
    """This frame's history length: ``min(previous + 1, max_length)`` at hits, 1 at misses.

    ``previous`` ``(B, 1, H, W)`` float samples (the reprojected length; anything at misses, NaN
    included); ``valid`` ``(B, 1, H, W)`` bool hits. Returns ``(B, 1, H, W)``, dtype of ``previous``.

    >>> history_length(torch.tensor([3.0, 7.0]), torch.tensor([True, False])).tolist()
    [4.0, 1.0]
    """
    return (torch.where(valid, previous, 0.0) + 1.0).clamp_max(max_length)


# ---------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class AccumulateSettings:
    """Exponential smoothing and its adaptive weight (one field per knob)."""

    alpha: float = DEFAULT_ALPHA  # weight of the current sample; with use_length its lower bound a_min
    use_length: bool = True  # a_eff = max(alpha, 1/n): exact running mean over the first 1/alpha frames
    max_length: float = HISTORY_LENGTH_MAX  # cap of the history length n (inf: never capped)
    moments: bool = True  # also smooth the second moment (variance, standard error)
    blur_tolerance: float | None = None  # tau_b, px^2: raise alpha so resampling blur stays below it
    base_blur_variance: float = 0.0  # sigma_G^2, px^2: the blur of one frame's own reconstruction
    signal_tolerance: float | None = None  # tau_eps, sample units: raise alpha where the signal changed
    signal_radius: int = SIGNAL_BLUR_RADIUS  # box radius (px) smoothing the residual before tau_eps

    def __post_init__(self):
        check_range(self.alpha, "alpha", 0.0, 1.0)
        if not self.use_length and self.alpha == 0:
            raise SettingsError("alpha = 0 needs use_length=True (alpha = 1/n, equal weights)")
        check_bool(self.use_length, "use_length")
        check_bool(self.moments, "moments")
        check_range(self.max_length, "max_length", 1.0)
        if self.blur_tolerance is not None:
            check_range(self.blur_tolerance, "blur_tolerance", 0.0, lo_open=True)
        check_range(self.base_blur_variance, "base_blur_variance", 0.0)
        if self.signal_tolerance is not None:
            check_range(self.signal_tolerance, "signal_tolerance", 0.0, lo_open=True)
        check_int(self.signal_radius, "signal_radius", 0)


DEFAULT_ACCUMULATE = AccumulateSettings()


class Accumulation(NamedTuple):
    """One frame's accumulated per-pixel state.

    Fields:
        mean: ``(B, C, H, W)`` float, the smoothed signal f_t (sample units).
        second_moment: ``(B, C, H, W)`` float, the smoothed square (units^2), or ``None``.
        length: ``(B, 1, H, W)`` float, history length n (samples; 1 after a miss, capped).
        weight_sq: ``(B, 1, H, W)`` float, sum of the squared sample weights (1 / effective N):
            ``Var(mean) = Var(sample) * weight_sq`` for iid samples.
        alpha: ``(B, 1, H, W)`` float, the weight the current sample got this frame (1 at misses).
    """

    mean: torch.Tensor
    second_moment: torch.Tensor | None
    length: torch.Tensor
    weight_sq: torch.Tensor
    alpha: torch.Tensor

    def variance(self) -> torch.Tensor:
        """``(B, C, H, W)`` unbiased per-pixel sample variance (units^2); 0 where only one sample.

        ``(m2 - mean^2) / (1 - weight_sq)``, the reliability-weighted estimator.
        """
        if self.second_moment is None:
            raise SettingsError("variance needs moments=True")
        raw = (self.second_moment - self.mean * self.mean).clamp_min(0.0)
        denom = 1.0 - self.weight_sq
        ok = denom > VARIANCE_DENOM_MIN
        return torch.where(ok, raw / torch.where(ok, denom, 1.0), 0.0)

    def standard_error(self) -> torch.Tensor:
        """``(B, C, H, W)`` standard error of ``mean``: ``sqrt(variance * weight_sq)``."""
        return (self.variance() * self.weight_sq).sqrt()

    def converged(self, max_length: float, max_error: float) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: the history is at its cap (``length >= max_length - LENGTH_CAP_SLACK``)
        and the :meth:`standard_error` of every channel is below ``max_error`` (sample units).

        Such a pixel gains next to nothing from another sample (Nehab et al. 2007 reuse it without
        reshading). Needs ``second_moment``; False wherever a value is not finite. The error is compared
        squared, ``variance * weight_sq < max_error ** 2`` (no square root: the compiled decision of
        :class:`tctorch.pipeline.FramePipeline` makes the same comparison).
        """
        return self.capped(max_length) & ((self.variance() * self.weight_sq) < max_error ** 2).all(1, keepdim=True)

    def capped(self, max_length: float) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: the history length is at its cap, ``length >= max_length - LENGTH_CAP_SLACK``
        (a bilinear fetch of capped lengths lands within rounding of the cap)."""
        return self.length >= max_length - LENGTH_CAP_SLACK

    def packed(self) -> list[torch.Tensor]:
        """The history fields in their packed order, ``[mean, second_moment (if any), length,
        weight_sq]``, each ``(B, ., H, W)`` in the dtype of ``mean`` (concatenated along dim 1 they
        make one buffer that a single fetch reprojects)."""
        parts = [self.mean]
        if self.second_moment is not None:
            parts.append(self.second_moment)
        return parts + [self.length.to(self.mean.dtype), self.weight_sq.to(self.mean.dtype)]


VARIANCE_DENOM_MIN = 1e-6  # 1 - weight_sq below this means one sample: variance unknown, reported 0
LENGTH_CAP_SLACK = 0.5  # samples: a bilinear fetch of capped lengths lands within rounding of the cap


# ---------------------------------------------------------------------------------- alpha bounds
def blur_weight(motion: torch.Tensor) -> torch.Tensor:
    """``w = (v_x (1 - v_x) + v_y (1 - v_y)) / 2`` with ``v = frac(motion)``: blur per resampling.

    ``motion`` ``(B, 2, H, W)`` float pixels -> ``(B, 1, H, W)`` px^2, in [0, 0.25]; non-finite
    motion gives 0.

    >>> blur_weight(torch.tensor([0.5, 1.25]).view(1, 2, 1, 1)).item()
    0.21875
    """
    v = motion - motion.floor()
    v = torch.where(torch.isfinite(v), v, 0.0)
    return (v * (1.0 - v)).mean(1, keepdim=True)


def resampling_error(mean: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` the error one more bilinear resampling by ``motion`` adds to ``mean``, to
    second order: ``|v_x (1 - v_x) d2x + v_y (1 - v_y) d2y| / 2`` (sample units), ``v = frac(motion)``.

    A bilinear tap at fractional offset ``v`` reads ``(1 - v) f(x - v) + v f(x + 1 - v)``: its
    offsets have mean 0 and second moment ``v (1 - v)``, so it returns ``f + v (1 - v) f'' / 2 + ...``
    per axis. ``d2x``, ``d2y`` are the central second differences of ``mean`` (replicated at the
    border). ``mean`` ``(B, C, H, W)`` float, any units; ``motion`` ``(B, 2, H, W)`` pixels (non-finite:
    no blur). 0 for integral motion.

    >>> m = torch.tensor([0.0, 1.0, 0.0]).view(1, 1, 1, 3)
    >>> resampling_error(m, torch.tensor([0.5, 0.0]).view(1, 2, 1, 1).expand(1, 2, 1, 3))[0, 0, 0].tolist()
    [0.125, 0.25, 0.125]
    """
    check_float(mean, "mean")
    d = check_shape(mean, ["B", "C", "H", "W"], "mean")
    check_shape(motion, [d["B"], 2, d["H"], d["W"]], "motion")
    if not mean.numel():
        return torch.zeros_like(mean)
    v = motion - motion.floor()
    v = torch.where(torch.isfinite(v), v, 0.0).to(mean.dtype)
    w = v * (1.0 - v)
    p = F.pad(mean, (1, 1, 1, 1), mode="replicate")
    c = p[..., 1:-1, 1:-1]
    d2x = p[..., 1:-1, 2:] - 2.0 * c + p[..., 1:-1, :-2]
    d2y = p[..., 2:, 1:-1] - 2.0 * c + p[..., :-2, 1:-1]
    return 0.5 * (w[:, :1] * d2x + w[:, 1:] * d2y).abs()


def blur_variance(velocity, alpha, base_variance: float = 0.0):
    """Yang et al.'s closed form ``sigma_G^2 + (1 - a)/a * (v_x(1-v_x) + v_y(1-v_y))/2`` (px^2).

    ``velocity``: ``(vx, vy)`` floats or a ``(..., 2)`` tensor (pixels/frame; only the
    fractional part matters); ``alpha`` float or tensor in (0, 1].

    >>> round(blur_variance((0.5, 0.0), 0.2), 6)
    0.5
    """
    if isinstance(velocity, torch.Tensor):
        v = velocity - velocity.floor()
        w = (v * (1 - v)).mean(-1)
    else:
        vx, vy = (float(c) - math.floor(float(c)) for c in velocity)
        w = (vx * (1 - vx) + vy * (1 - vy)) / 2.0
    return base_variance + (1.0 - alpha) / alpha * w


def alpha_blur_bound(motion: torch.Tensor, tolerance: float, base_variance: float = 0.0) -> torch.Tensor:
    """Smallest alpha keeping the blur variance <= ``tolerance``: ``1 / (1 + (tau_b - sigma_G^2) / w)``.

    Args:
        motion: ``(B, 2, H, W)`` float, backward motion in pixels.
        tolerance: tau_b, px^2 (> 0).
        base_variance: sigma_G^2, px^2.
    Returns:
        ``(B, 1, H, W)`` in [0, 1], dtype of ``motion``: 0 where the motion is integral (no
        blur), 1 where ``tolerance <= base_variance``.

    >>> alpha_blur_bound(torch.full((1, 2, 1, 1), 0.5), 0.5).item()
    0.3333333432674408
    """
    check_float(motion, "motion")
    check_shape(motion, ["B", 2, "H", "W"], "motion")
    tau = check_range(tolerance, "tolerance", 0.0, lo_open=True)
    sg = check_range(base_variance, "base_variance", 0.0)
    w = blur_weight(motion)
    if tau <= sg:
        return torch.ones_like(w)
    return w / (w + (tau - sg))


def simulate_blur_variance(velocity: Sequence[float], alpha: float, dtype=torch.float64) -> float:
    """Blur variance (px^2, mean of x and y) of repeated resampling under an EMA, by simulation.

    An impulse is resampled ``k`` times by :func:`tctorch.core.reproject.fetch` (bilinear) at the constant
    backward motion ``-velocity`` (the signal moves by ``velocity`` per frame), and the EMA weight
    ``a (1 - a)^k`` of each resampled copy is accumulated (the weights are cut at
    ``BLUR_SIM_WEIGHT_CUTOFF``; the tail weight goes to the last copy); the result is the weighted
    second moment of the copies about their true positions ``k * velocity``. This is the
    tabulation Yang et al. 2009 use, run on this library's own reconstruction filter. Only the
    fractional part of the velocity blurs: the impulse is kept near the centre by taking whole
    pixels out of the step (exact), so the image only needs to hold its spread.

    Args:
        velocity: ``(v_x, v_y)`` pixels/frame.
        alpha: EMA weight in (0, 1].
        dtype: of the simulated image.

    >>> round(simulate_blur_variance((0.5, 0.0), 0.5), 4)
    0.125
    """
    a = check_range(alpha, "alpha", 0.0, 1.0, lo_open=True)
    vx, vy = (float(c) - math.floor(float(c)) for c in velocity)
    frames = 1 if a == 1.0 else int(min(BLUR_SIM_MAX_FRAMES,
                                        math.ceil(math.log(BLUR_SIM_WEIGHT_CUTOFF / a) / math.log1p(-a)) + 1))
    n = int(2 * math.ceil(8 * math.sqrt(frames * 0.25) + 6) + 3)
    c0 = n // 2
    img = torch.zeros(1, 1, n, n, dtype=dtype)
    img[0, 0, c0, c0] = 1.0
    rs = ReprojectSettings(filter="bilinear", depth=False, normal=False, object_id=False, background=False,
                           outside=True)

    def taps_for(sx: float, sy: float):  # the content moves by (sx, sy) px
        motion = torch.empty(1, 2, n, n, dtype=dtype)
        motion[:, 0], motion[:, 1] = -sx, -sy
        gb = GBuffer(hit=torch.ones(1, 1, n, n, dtype=torch.bool), motion=motion)
        return reprojection_taps(gb, gb, rs)

    # a step that would carry the impulse a pixel off centre moves it by v - 1 instead: the
    # same fractional resampling, with the integer pixel taken back exactly
    steps = {(rx, ry): taps_for(vx - rx, vy - ry) for rx in (0, 1) for ry in (0, 1)}
    pos = np.arange(n, dtype=np.float64) + 0.5
    ox = oy = 0.0  # the impulse's true offset from the centre pixel (after the integer rolls)
    total, wsum = 0.0, 0.0
    for k in range(frames):
        wk = a * (1 - a) ** k if k < frames - 1 else (1 - a) ** k  # the tail weight, so they sum to 1
        cx, cy = c0 + 0.5 + ox, c0 + 0.5 + oy
        # marginals (the moments are separable), in numpy: a small single-threaded reduction
        m = img[0, 0].detach().cpu().double().numpy()
        mx, my = m.sum(0), m.sum(1)
        var = (float(mx @ (pos - cx) ** 2) + float(my @ (pos - cy) ** 2)) / (2 * float(mx.sum()))
        total += wk * var
        wsum += wk
        if k + 1 < frames:
            rx, ry = int(ox + vx >= 1.0), int(oy + vy >= 1.0)
            img = fetch(img, steps[rx, ry])
            ox, oy = ox + vx - rx, oy + vy - ry
    return total / wsum


def blur_variance_table(velocities: Sequence[float], alphas: Sequence[float]) -> dict:
    """Simulated vs closed-form blur variance over a grid of fractional velocities ``(v, 0)`` and ``(v, v)`` and alphas.

    Returns ``{"velocity": [...], "alpha": [...], "simulated_x": [[...]], "formula_x": [[...]],
    "simulated_xy": ..., "formula_xy": ...}`` with rows per velocity, columns per alpha (px^2).
    """
    out = {"velocity": list(map(float, velocities)), "alpha": list(map(float, alphas))}
    for tag, vel in (("x", lambda v: (v, 0.0)), ("xy", lambda v: (v, v))):
        out["simulated_" + tag] = [[simulate_blur_variance(vel(v), a) for a in alphas] for v in velocities]
        out["formula_" + tag] = [[blur_variance(vel(v), a) for a in alphas] for v in velocities]
    return out


def signal_residual(sample: torch.Tensor, history: torch.Tensor, valid: torch.Tensor | None = None,
                    radius: int = SIGNAL_BLUR_RADIUS) -> torch.Tensor:
    """Box-blurred ``|mean_c(sample - history)|`` over valid pixels: the signal change estimate.

    The residual is averaged over channels with its sign, then box-averaged over the valid
    pixels of a ``(2 radius + 1)^2`` window (so zero-mean noise and aliasing cancel), then its
    magnitude is taken. ``(B, 1, H, W)`` in sample units, 0 at misses.

    >>> signal_residual(torch.ones(1, 3, 4, 4), torch.zeros(1, 3, 4, 4)).shape
    torch.Size([1, 1, 4, 4])
    """
    check_float(sample, "sample")
    d = check_shape(sample, ["B", "C", "H", "W"], "sample")
    check_shape(history, [d["B"], d["C"], d["H"], d["W"]], "history")
    if valid is None:
        valid = torch.ones(d["B"], 1, d["H"], d["W"], dtype=torch.bool, device=sample.device)
    check_shape(valid, [d["B"], 1, d["H"], d["W"]], "valid")
    r = torch.where(valid, sample - torch.where(valid, history, sample), 0.0).mean(1, keepdim=True)
    if d["H"] * d["W"] * d["B"] == 0:
        return r
    return torch.where(valid, window.masked_mean(r, valid, radius).abs(), 0.0)


def alpha_signal_bound(sample: torch.Tensor, history: torch.Tensor, tolerance: float,
                       valid: torch.Tensor | None = None, radius: int = SIGNAL_BLUR_RADIUS) -> torch.Tensor:
    """Smallest alpha whose lag error ``(1 - alpha) |eps|`` stays <= ``tolerance``: ``1 - tau_eps / |eps|``.

    ``eps`` is :func:`signal_residual`. Returns ``(B, 1, H, W)`` in [0, 1] (0 where the signal
    did not change by more than ``tolerance``), dtype of ``sample``.

    >>> s, h = torch.ones(1, 1, 3, 3), torch.zeros(1, 1, 3, 3)
    >>> alpha_signal_bound(s, h, 0.25)[0, 0, 1, 1].item()
    0.75
    """
    tau = check_range(tolerance, "tolerance", 0.0, lo_open=True)
    eps = signal_residual(sample, history, valid, radius)
    return (1.0 - tau / eps.clamp_min(tau)).clamp(0.0, 1.0)


# ---------------------------------------------------------------------------------- core step
def accumulate(sample: torch.Tensor, history: Accumulation | None, valid: torch.Tensor | None,
               settings: AccumulateSettings | None = None, motion: torch.Tensor | None = None,
               alpha: torch.Tensor | float | None = None) -> Accumulation:
    """One step of amortized sampling over an already reprojected history.

    Args:
        sample: ``(B, C, H, W)`` float, this frame's samples.
        history: the previous :class:`Accumulation` reprojected into this frame
            (:func:`reproject_accumulation`), or ``None`` (first frame: everything misses).
        valid: ``(B, 1, H, W)`` bool cache hits (``None``: all hit, when ``history`` is given).
        settings: :class:`AccumulateSettings`.
        motion: ``(B, 2, H, W)`` backward motion, pixels; needed if ``blur_tolerance`` is set.
        alpha: optional float/tensor overriding ``settings.alpha`` (a tensor keeps gradients).
    Returns:
        the new :class:`Accumulation`. At misses: ``mean = sample``, ``length = 1``,
        ``weight_sq = 1``, ``alpha = 1``; NaN/Inf in the history there never enter.

    >>> acc = accumulate(torch.ones(1, 3, 2, 2), None, None)
    >>> acc.mean.shape, acc.length.max().item()
    (torch.Size([1, 3, 2, 2]), 1.0)
    """
    s = DEFAULT_ACCUMULATE if settings is None else settings
    if not isinstance(s, AccumulateSettings):
        raise DTypeError(f"settings: expected AccumulateSettings, got {type(s).__name__}")
    check_float(sample, "sample")
    d = check_shape(sample, ["B", "C", "H", "W"], "sample")
    b, c, h, w = d["B"], d["C"], d["H"], d["W"]
    dt, dev = sample.dtype, sample.device
    ones = torch.ones(b, 1, h, w, dtype=dt, device=dev)
    if history is None:
        m2 = sample * sample if s.moments else None
        return Accumulation(sample, m2, ones, ones, ones)
    if not isinstance(history, Accumulation):
        raise DTypeError(f"history: expected an Accumulation, got {type(history).__name__}")
    check_shape(history.mean, [b, c, h, w], "history.mean")
    check_shape(history.length, [b, 1, h, w], "history.length")
    check_shape(history.weight_sq, [b, 1, h, w], "history.weight_sq")
    if valid is None:
        valid = torch.ones(b, 1, h, w, dtype=torch.bool, device=dev)
    check_dtype(valid, [torch.bool], "valid")
    check_shape(valid, [b, 1, h, w], "valid")
    check_same_device(("sample", sample), ("history.mean", history.mean), ("valid", valid))
    a_min = s.alpha if alpha is None else alpha
    if isinstance(a_min, torch.Tensor):
        check_float(a_min, "alpha")
        a_min = a_min.to(dt)
    else:
        check_range(a_min, "alpha", 0.0, 1.0)
    length = history_length(history.length.to(dt), valid, s.max_length)
    if s.use_length:
        a = history_alpha(length, a_min)
    else:
        a = (a_min * ones) if isinstance(a_min, torch.Tensor) else torch.full_like(ones, float(a_min))
    if s.blur_tolerance is not None:
        if motion is None:
            raise SettingsError("blur_tolerance needs the motion argument")
        check_shape(motion, [b, 2, h, w], "motion")
        a = torch.maximum(a, alpha_blur_bound(motion, s.blur_tolerance, s.base_blur_variance).to(dt))
    if s.signal_tolerance is not None:
        a = torch.maximum(a, alpha_signal_bound(sample, history.mean, s.signal_tolerance, valid, s.signal_radius))
    a = torch.where(valid, a, 1.0)
    mean = ema(history.mean, sample, a, valid)
    m2 = None
    if s.moments:
        if history.second_moment is None:
            raise SettingsError("moments=True needs history.second_moment")
        m2 = ema(history.second_moment, sample * sample, a, valid)
    wsq_hist = torch.where(valid, history.weight_sq.to(dt), 1.0)
    weight_sq = a * a + (1.0 - a) ** 2 * wsq_hist
    return Accumulation(mean, m2, length, weight_sq, a)


def reproject_accumulation(state: Accumulation, taps: ReprojectionTaps) -> Accumulation:
    """Every field of ``state`` (the previous frame's) read through ``taps`` (one packed fetch).

    Returns an :class:`Accumulation` in the current frame; 0 at misses (``accumulate`` resets
    them); ``alpha`` is carried unchanged in shape (the reprojected previous alpha).

    >>> from tctorch.core.reproject import ReprojectSettings, reprojection_taps
    >>> gb = GBuffer(hit=torch.ones(1, 1, 2, 3, dtype=torch.bool), motion=torch.zeros(1, 2, 2, 3))
    >>> taps = reprojection_taps(gb, gb, ReprojectSettings(depth=False, normal=False, object_id=False))
    >>> reproject_accumulation(accumulate(torch.rand(1, 3, 2, 3), None, None), taps).mean.shape
    torch.Size([1, 3, 2, 3])
    """
    if not isinstance(state, Accumulation):
        raise DTypeError(f"state: expected an Accumulation, got {type(state).__name__}")
    parts = state.packed() + [state.alpha.to(state.mean.dtype)]
    sizes = [p.shape[1] for p in parts]
    packed = torch.cat(parts, 1)
    # the identity fetch into a buffer of its own is one compiled pass (fetch: kernels.masked_copy)
    got = torch.split(fetch(packed, taps, out=torch.empty_like(packed) if taps.identity else None), sizes, 1)
    if state.second_moment is not None:
        return Accumulation(got[0], got[1], got[2], got[3], got[4])
    return Accumulation(got[0], None, got[1], got[2], got[3])


# ---------------------------------------------------------------------------------- module
class Accumulator(nn.Module):
    """``nn.Module`` holding :class:`AccumulateSettings`; ``forward(...) == accumulate(..., settings)``."""

    def __init__(self, settings: AccumulateSettings | None = None, **kwargs):
        super().__init__()
        self.settings = resolve_settings(AccumulateSettings, settings, kwargs, exclusive="Accumulator")

    def forward(self, sample: torch.Tensor, history: Accumulation | None, valid: torch.Tensor | None,
                motion: torch.Tensor | None = None, alpha=None) -> Accumulation:
        return accumulate(sample, history, valid, self.settings, motion, alpha)

    def extra_repr(self) -> str:
        return repr(self.settings)


# ------------------------------------------------------------------------------------ refresh
DEFAULT_REFRESH_FRACTION = 1.0 / 16.0  # a lighting change reaches every converged pixel within 16 frames
REFRESH_HASH = (73856093, 19349663)  # primes of the per-pixel refresh phase (a spatial hash: no stripes)


def refresh_mask(shape: Sequence[int], index: int, fraction: float, device=None) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: the pixels the periodic refresh reshades at frame ``index`` of ``(B, H, W)`` frames
    (``shape``: three ints, a frame's :attr:`~tctorch.core.frame.Frame.shape`).

    With ``period = ceil(1 / fraction)``, pixel ``(i, j)`` is refreshed when
    ``(index + phase(i, j)) % period == 0``, its phase a spatial hash of ``(i, j)``: every pixel once in
    any ``period`` consecutive frames, about ``1 / period`` of them per frame, spread over the image.

    >>> m = refresh_mask((1, 4, 8), 0, 0.25)
    >>> sum(int(refresh_mask((1, 4, 8), t, 0.25).sum()) for t in range(4))
    32
    """
    if isinstance(shape, torch.Size | tuple | list) and len(shape) == 3 and all(isinstance(v, int) for v in shape):
        b, h, w = shape
    else:
        raise ShapeError(f"shape: expected (B, H, W), three ints (a frame's shape), got {shape!r}")
    phase, period = refresh_phase(h, w, fraction, device)
    # (index + phase) % period == 0 exactly where phase == (-index) % period: one comparison per pixel
    return (phase == (-int(index)) % period).expand(b, 1, h, w)


def refresh_phase(h: int, w: int, fraction: float, device=None) -> tuple[torch.Tensor, int]:
    """``(phase, period)`` of :func:`refresh_mask`: ``(H, W)`` int64 per-pixel phase in ``[0, period)`` (made once
    per size and period, read-only) and ``period = ceil(1 / fraction)``; frame ``index`` refreshes the pixels
    whose phase is ``(-index) % period``."""
    period = math.ceil(1.0 / check_range(fraction, "fraction", 0.0, 1.0, lo_open=True))
    dev = torch.device("cpu") if device is None else torch.device(device)
    return _refresh_phase(int(h), int(w), period, dev), period


@functools.lru_cache(maxsize=8)
def _refresh_phase(h: int, w: int, period: int, device: torch.device) -> torch.Tensor:
    """``(H, W)`` int64 per-pixel refresh phase in ``[0, period)`` (the same every frame: made once)."""
    i = torch.arange(h, dtype=torch.int64, device=device)[:, None]
    j = torch.arange(w, dtype=torch.int64, device=device)[None, :]
    return torch.bitwise_xor(i * REFRESH_HASH[0], j * REFRESH_HASH[1]) % period
