"""Amortized sampling: exponential smoothing over reprojected history, moments, alpha bounds.

API summary (images ``(B, C, H, W)``; per-pixel scalars ``(B, 1, H, W)``; dtype/device follow the
inputs):

* ``equivalent_samples(alpha) = (2 - alpha) / alpha`` — iid samples an EMA is worth (N_alpha).
* ``ema(history, sample, alpha, valid=None, out=None)`` — ``lerp(history, sample, alpha)``, the
  sample itself at misses; differentiable w.r.t. all three.
* ``history_alpha(length, alpha_min)`` — ``max(alpha_min, 1 / length)``.
* ``AccumulateSettings`` — alpha, history length (start-up running mean, reset on a miss), cap,
  moments, blur and signal-change alpha bounds.
* ``Accumulation(mean, second_moment, length, weight_sq, alpha)`` — one frame's accumulated state;
  ``.variance()`` (unbiased, per pixel) and ``.standard_error()``.
* ``accumulate(sample, history, valid, settings=None, motion=None, alpha=None) -> Accumulation``
  — one step of the functional core (``history`` already reprojected, e.g. by
  ``reproject_accumulation``; ``None`` on the first frame).
* ``reproject_accumulation(state, taps) -> Accumulation`` — every history field through one
  :class:`tctorch.core.reproject.ReprojectionTaps` (one packed fetch).
* Alpha bounds: ``blur_weight(motion)``, ``blur_variance(v, alpha, base_variance)`` (Yang et al.
  2009), ``simulate_blur_variance(velocity, alpha, ...)`` and ``blur_variance_table(...)`` (the
  numerical tabulation), ``alpha_blur_bound(motion, tolerance, base_variance)``,
  ``signal_residual(sample, history, valid, radius)``, ``alpha_signal_bound(...)``.
* ``ReprojectionCache`` — the stateful path: preallocated history, length, moments, previous
  G-buffer; ``reproject(gbuffer)`` then ``accumulate(sample)``, or ``update(sample, gbuffer)``;
  ``reset()``.
* ``Accumulator(nn.Module)`` — holds ``AccumulateSettings``; ``forward == accumulate``.
* ``shade_misses(shader, valid, gbuffer, out)`` — call ``shader`` on the missed pixels only,
  gathered to ``(N, C)`` rows, and scatter the result into ``out``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .camera import Camera
from .checks import check_dtype, check_float, check_range, check_same_device, check_shape, check_tensor, settings_from
from .errors import DTypeError, SettingsError, ShapeError, StaleInputError
from .gbuffer import GBuffer
from . import kernels
from .reproject import (ReprojectSettings, Reprojection, ReprojectionTaps,
                        _cameras_equal, _geometry_dtype, _motion_static, _native_args, _native_ok, fetch,
                        reprojection_taps)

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
        if not isinstance(self.use_length, bool) or not isinstance(self.moments, bool):
            raise SettingsError("use_length and moments: expected bools")
        check_range(self.max_length, "max_length", 1.0)
        if self.blur_tolerance is not None:
            check_range(self.blur_tolerance, "blur_tolerance", 0.0, lo_open=True)
        check_range(self.base_blur_variance, "base_blur_variance", 0.0)
        if self.signal_tolerance is not None:
            check_range(self.signal_tolerance, "signal_tolerance", 0.0, lo_open=True)
        if isinstance(self.signal_radius, bool) or not isinstance(self.signal_radius, int) or self.signal_radius < 0:
            raise SettingsError(f"signal_radius: expected an int >= 0, got {self.signal_radius!r}")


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


VARIANCE_DENOM_MIN = 1e-6  # 1 - weight_sq below this means one sample: variance unknown, reported 0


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


def _masked_box(x: torch.Tensor, mask: torch.Tensor, radius: int) -> torch.Tensor:
    if radius == 0:
        return torch.where(mask, x, 0.0)
    k = 2 * radius + 1
    m = mask.to(x.dtype)
    num = F.avg_pool2d(torch.where(mask, x, 0.0), k, 1, radius, count_include_pad=True)
    den = F.avg_pool2d(m, k, 1, radius, count_include_pad=True)
    return torch.where(den > 0, num / torch.where(den > 0, den, 1.0), 0.0)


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
    return torch.where(valid, _masked_box(r, valid, radius).abs(), 0.0)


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
    n_hist = torch.where(valid, history.length.to(dt), 0.0)
    length = (n_hist + 1.0).clamp_max(s.max_length)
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


def _pack(state: Accumulation) -> list[torch.Tensor]:
    parts = [state.mean]
    if state.second_moment is not None:
        parts.append(state.second_moment)
    parts += [state.length.to(state.mean.dtype), state.weight_sq.to(state.mean.dtype)]
    return parts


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
    parts = _pack(state) + [state.alpha.to(state.mean.dtype)]
    sizes = [p.shape[1] for p in parts]
    got = torch.split(fetch(torch.cat(parts, 1), taps), sizes, 1)
    if state.second_moment is not None:
        return Accumulation(got[0], got[1], got[2], got[3], got[4])
    return Accumulation(got[0], None, got[1], got[2], got[3])


# ---------------------------------------------------------------------------------- shading of misses
def shade_misses(shader: Callable[[dict, torch.Tensor], torch.Tensor], valid: torch.Tensor,
                 gbuffer: GBuffer | dict, out: torch.Tensor, layers: Sequence[str] | None = None) -> torch.Tensor:
    """Shade only the pixels where ``valid`` is False, in place in ``out``.

    The missed pixels are gathered: every requested G-buffer layer ``(B, C_l, H, W)`` becomes
    ``(N, C_l)`` rows (N = number of misses, row order = ``valid``'s flattened order), and
    ``shader(rows: dict[str, Tensor (N, C_l)], pixels: int64 Tensor (N, 3) of (b, i, j))`` must
    return ``(N, C)`` values, which are scattered into ``out`` ``(B, C, H, W)``. Nothing is called
    when nothing misses.

    Args:
        shader: the user's shading function on the subset.
        valid: ``(B, 1, H, W)`` bool cache hits.
        gbuffer: a :class:`GBuffer` or a dict of ``(B, C_l, H, W)`` layers.
        out: ``(B, C, H, W)`` buffer, written at the misses only.
        layers: names to pass (default: every layer present).
    Returns:
        ``out``.

    >>> out = torch.zeros(1, 1, 2, 2)
    >>> v = torch.tensor([[[[True, False], [False, True]]]])
    >>> gb = GBuffer(hit=v, depth=torch.full((1, 1, 2, 2), 3.0))
    >>> shade_misses(lambda r, p: r["depth"] * 2, v, gb, out)[0, 0].tolist()
    [[0.0, 6.0], [6.0, 0.0]]
    """
    check_dtype(valid, [torch.bool], "valid")
    d = check_shape(valid, ["B", 1, "H", "W"], "valid")
    check_shape(out, [d["B"], "C", d["H"], d["W"]], "out")
    src = gbuffer.layers() if isinstance(gbuffer, GBuffer) else dict(gbuffer)
    names = list(src) if layers is None else list(layers)
    miss = ~valid[:, 0]
    pix = miss.nonzero()
    if pix.shape[0] == 0:
        return out
    rows = {}
    for k in names:
        if k not in src or src[k] is None:
            raise SettingsError(f"shade_misses: layer {k!r} not in the G-buffer")
        t = src[k]
        check_shape(t, [d["B"], "*", d["H"], d["W"]], k)
        rows[k] = t.permute(0, 2, 3, 1)[miss]
    vals = shader(rows, pix)
    check_tensor(vals, "shader result")
    check_shape(vals, [pix.shape[0], out.shape[1]], "shader result")
    o = out.permute(0, 2, 3, 1)
    o[miss] = vals.to(out.dtype)
    return out


# ---------------------------------------------------------------------------------- stateful cache
class ReprojectionCache:
    """Frame-to-frame history of a ``C``-channel signal: preallocated, updated in place.

    Holds the accumulated mean, second moment, history length and weight sum (one packed
    buffer), and the previous frame's G-buffer layers the miss tests need. Per frame::

        rep = cache.reproject(gbuffer)          # valid mask, reprojected mean (fetch only)
        ...shade rep.valid == False pixels...   # e.g. shade_misses(...)
        mean = cache.accumulate(sample)         # blend, store gbuffer as "previous"

    or ``cache.update(sample, gbuffer)``. The returned tensors are views of internal buffers,
    valid until the next call. After :meth:`reset` (and at construction) every pixel misses.

    The previous frame's layers are kept *by reference* (no copy per frame): ``hit`` (bool),
    ``depth`` and ``normal`` (in the geometry dtype, the buffers' dtype promoted to at least
    float32) and ``object_id`` (int32), those the enabled miss tests read, are held as the very
    tensors of the G-buffer passed to :meth:`update` (or :meth:`accumulate`) when they are
    contiguous and of those dtypes (else as converted copies). So the caller must not modify
    those tensors in place until the next frame's :meth:`update` / :meth:`reproject` has run:
    render each frame into new tensors (or ones no longer held). An in-place change made by a
    torch operation is detected (the tensor's version counter) and raises
    :class:`~tctorch.core.errors.StaleInputError` at the next call; writes that bypass torch (numpy
    views, native code writing through ``data_ptr``) cannot be seen. A renderer that writes every
    frame into the same tensors passes ``copy_previous=True``.

    Args:
        channels, height, width, batch: the signal's shape ``(batch, channels, height, width)``.
        reproject: :class:`ReprojectSettings` (which G-buffer layers are stored follows it).
        accumulate: :class:`AccumulateSettings`.
        dtype, device: of the buffers.
        copy_previous: copy the previous frame's layers into the cache's own buffers each frame
            instead of keeping references (same results, one more pass over those layers).

    >>> cache = ReprojectionCache(3, 2, 4, reproject=ReprojectSettings(depth=False, normal=False, object_id=False))
    >>> gb = GBuffer(hit=torch.ones(1, 1, 2, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 2, 4))
    >>> cache.update(torch.ones(1, 3, 2, 4), gb).shape, cache.update(torch.zeros(1, 3, 2, 4), gb)[0, 0, 0, 0].item()
    (torch.Size([1, 3, 2, 4]), 0.5)
    """

    def __init__(self, channels: int, height: int, width: int, batch: int = 1,
                 reproject: ReprojectSettings | None = None, accumulate: AccumulateSettings | None = None,
                 dtype=torch.float32, device=None, copy_previous: bool = False):
        for name, v in (("channels", channels), ("height", height), ("width", width), ("batch", batch)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise SettingsError(f"{name}: expected an int >= 0, got {v!r}")
        if dtype not in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
            raise DTypeError(f"dtype: expected a floating dtype, got {dtype}")
        if not isinstance(copy_previous, bool):
            raise SettingsError(f"copy_previous: expected a bool, got {copy_previous!r}")
        self.copy_previous = copy_previous
        self.reproject_settings = reproject or ReprojectSettings()
        self.settings = accumulate or AccumulateSettings()
        self.shape = (batch, channels, height, width)
        self.dtype, self.device = dtype, torch.device(device) if device is not None else torch.device("cpu")
        c = channels
        self._sizes = [c] + ([c] if self.settings.moments else []) + [1, 1]
        k = sum(self._sizes)
        z = dict(dtype=dtype, device=self.device)
        self._state = torch.zeros(batch, k, height, width, **z)
        self._fetched = torch.zeros(batch, k, height, width, **z)
        self._alpha = torch.ones(batch, 1, height, width, **z)
        self._valid = torch.zeros(batch, 1, height, width, dtype=torch.bool, device=self.device)
        self._prev: GBuffer | None = None
        self._prev_camera: Camera | None = None
        self._pending_camera: Camera | None = None
        self._pending_taps: ReprojectionTaps | None = None
        self._prev_sets: list[dict[str, torch.Tensor]] = [{}, {}]  # ping-pong "previous" layers
        self._prev_set = 0
        self._prev_slope: torch.Tensor | None = None
        self._prev_slope_hit = False  # _prev_slope's sign bit carries the previous hits
        self._lent: list[tuple[str, torch.Tensor, int]] = []  # caller's tensors held: (layer, tensor, version)
        self._pending: GBuffer | None = None
        self._has_history = False

    # ------------------------------------------------------------------ views
    def _split(self, t: torch.Tensor):
        return torch.split(t, self._sizes, 1)

    @property
    def mean(self) -> torch.Tensor:
        """``(B, C, H, W)`` the accumulated signal (view)."""
        return self._split(self._state)[0]

    @property
    def second_moment(self) -> torch.Tensor | None:
        return self._split(self._state)[1] if self.settings.moments else None

    @property
    def length(self) -> torch.Tensor:
        """``(B, 1, H, W)`` history length n."""
        return self._split(self._state)[-2]

    @property
    def weight_sq(self) -> torch.Tensor:
        return self._split(self._state)[-1]

    @property
    def valid(self) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: the hits of the last :meth:`reproject`."""
        return self._valid

    @property
    def alpha(self) -> torch.Tensor:
        """``(B, 1, H, W)`` the alpha of the last :meth:`accumulate` (1 at misses)."""
        return self._alpha

    def state(self) -> Accumulation:
        """The current :class:`Accumulation` (views of the buffers)."""
        return Accumulation(self.mean, self.second_moment, self.length, self.weight_sq, self._alpha)

    def variance(self) -> torch.Tensor:
        return self.state().variance()

    def standard_error(self) -> torch.Tensor:
        return self.state().standard_error()

    # ------------------------------------------------------------------ frame steps
    def reset(self) -> None:
        """Forget the history: the next frame misses everywhere."""
        self._state.zero_()
        self._fetched.zero_()
        self._alpha.fill_(1.0)
        self._valid.zero_()
        self._prev = None
        self._prev_slope = None
        self._prev_slope_hit = False
        self._lent = []
        self._prev_camera = None
        self._pending = None
        self._has_history = False

    def _check_gbuffer(self, gbuffer: GBuffer):
        if not isinstance(gbuffer, GBuffer):
            raise DTypeError(f"gbuffer: expected a GBuffer, got {type(gbuffer).__name__}")
        b, _, h, w = self.shape
        if gbuffer.shape != (b, h, w):
            raise ShapeError(f"gbuffer: expected (B, H, W) = {(b, h, w)}, got {gbuffer.shape}")

    def reproject(self, gbuffer: GBuffer, camera: Camera | None = None) -> Reprojection:
        """Reproject the stored history into ``gbuffer``'s frame (no blending yet).

        Returns ``Reprojection(values = reprojected mean (view), valid, taps)``.
        """
        self._check_gbuffer(gbuffer)
        self._needed_layers(gbuffer)
        self._check_lent()
        if not self._has_history:
            self._valid.zero_()
            self._fetched.zero_()
            taps = None
        else:
            taps = reprojection_taps(gbuffer, self._prev, self.reproject_settings, camera, self._prev_camera)
            fetch(self._state, taps, out=self._fetched)
            self._valid.copy_(taps.valid)
        self._pending = gbuffer
        self._pending_camera = camera
        self._pending_taps = taps
        return Reprojection(self._split(self._fetched)[0], self._valid, taps)

    def accumulate(self, sample: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """Blend ``sample`` ``(B, C, H, W)`` into the history reprojected by the last :meth:`reproject`.

        Returns the new mean (a view); stores the G-buffer of that frame as "previous".
        """
        if self._pending is None:
            raise SettingsError("ReprojectionCache.accumulate: call reproject(gbuffer) first")
        check_float(sample, "sample")
        check_shape(sample, list(self.shape), "sample")
        s = self.settings
        sample = sample.to(self.dtype)
        parts = self._split(self._fetched)
        out = self._split(self._state)
        valid = self._valid
        if motion is None and s.blur_tolerance is not None:
            motion = self._pending.motion
        hist = Accumulation(parts[0], parts[1] if s.moments else None, parts[-2], parts[-1], self._alpha)
        if s.blur_tolerance is None and s.signal_tolerance is None:
            self._fast_step(sample, hist, valid, out)
        else:
            acc = accumulate(sample, hist, valid, s, motion)
            for dst, src in zip(out, _pack(acc)):
                dst.copy_(src)
            self._alpha.copy_(acc.alpha)
        self._store_previous(self._pending)
        self._prev_camera = self._pending_camera
        self._pending = None
        self._has_history = True
        return out[0]

    def _fast_step(self, sample, hist: Accumulation, valid, out):
        """The in-place path: alpha per pixel, then torch.lerp(..., out=) into the state."""
        s = self.settings
        length = out[-2]
        torch.mul(hist.length, valid, out=length)  # 0 at misses (fetch already gives 0 there)
        length.add_(1.0).clamp_(max=s.max_length)
        a = self._alpha
        if s.use_length:
            torch.reciprocal(length, out=a)
            a.clamp_(min=s.alpha)
        else:
            a.fill_(s.alpha)
        a.masked_fill_(~valid, 1.0)
        torch.lerp(hist.mean, sample, a, out=out[0])
        if s.moments:
            torch.lerp(hist.second_moment, sample * sample, a, out=out[1])
        # weight_sq = a^2 + (1 - a)^2 * wsq_hist
        wsq = out[-1]
        one_m = 1.0 - a
        torch.mul(one_m * one_m, hist.weight_sq, out=wsq)
        wsq.addcmul_(a, a)

    def update(self, sample: torch.Tensor, gbuffer: GBuffer, camera: Camera | None = None) -> torch.Tensor:
        """:meth:`reproject` + :meth:`accumulate` for one frame; returns the new mean (view).

        On the CPU with float32/float64 buffers (and no blur/signal bound) this runs the fused
        compiled kernel: taps, the packed history fetch and the EMA in one pass over the pixels,
        with the same results as the two-step path.
        """
        self._check_lent()
        fuse = self._can_fuse(sample, gbuffer, camera)
        if fuse:
            return self._fused_update(sample, gbuffer, camera, identity=fuse == "identity")
        self.reproject(gbuffer, camera)
        return self.accumulate(sample)

    def _can_fuse(self, sample, gbuffer, camera):
        """False, "identity" (a static frame: no gather at all) or "general"."""
        s = self.settings
        if not self._has_history or s.blur_tolerance is not None or s.signal_tolerance is not None:
            return False
        if self.dtype not in (torch.float32, torch.float64) or not isinstance(gbuffer, GBuffer):
            return False
        motion = gbuffer.motion
        if motion is None or not isinstance(sample, torch.Tensor) or tuple(sample.shape) != self.shape:
            return False
        if _geometry_dtype(motion.dtype) != self.dtype or not sample.is_floating_point():
            return False
        if not _native_ok(sample, motion, self._state, *(t for _, t in gbuffer.items())):
            return False
        if gbuffer.shape != (self.shape[0], self.shape[2], self.shape[3]) or motion.numel() == 0:
            return False
        if not kernels.size_ok(self.shape[2] * self.shape[3]):
            return False
        if self._prev is None or self._prev.shape != gbuffer.shape:
            return False
        static = _cameras_equal(camera, self._prev_camera) and _motion_static(motion)
        return "identity" if static else "general"

    def _fused_update(self, sample, gbuffer, camera, identity: bool) -> torch.Tensor:
        need = self._needed_layers(gbuffer)
        s, rs = self.settings, self.reproject_settings
        nxt = 1 - self._prev_set
        lent, copied = self._split_layers(gbuffer, need)
        with_slope = "depth" in need and rs.depth_slope > 0
        bufs = self._layer_buffers(nxt, gbuffer, copied + (["slope"] if with_slope else []))
        # the kernel writes the copied layers and this frame's slope map for the next frame
        store = {k: bufs[k] for k in copied}
        store["cur_hit"] = gbuffer.hit.contiguous().view(torch.uint8)
        if "hit" in store:
            store["hit"] = store["hit"].view(torch.uint8)
        if "depth" in need:
            store["cur_depth"] = gbuffer.depth.to(self.dtype).contiguous()
            if with_slope:
                store["slope"] = bufs["slope"]
        args, keep = _native_args(gbuffer, self._prev, rs, self.dtype, prev_slope=self._prev_slope,
                                  identity=identity, store=store, prev_slope_hit=self._prev_slope_hit,
                                  store_slope_hit=rs.background)
        smp = sample.to(self.dtype).contiguous()
        kernels.cache_step(args, self.shape[1], s.moments, self._state, smp, s.alpha, s.use_length,
                           s.max_length, self._fetched, self._valid.view(torch.uint8), self._alpha)
        del keep, store
        self._state, self._fetched = self._fetched, self._state
        self._prev_set = nxt
        self._keep_previous(lent, {k: bufs[k] for k in copied})
        self._prev_slope = bufs["slope"] if with_slope else None
        self._prev_slope_hit = with_slope and rs.background
        self._prev_camera = camera
        self._pending = None
        return self.mean

    def _needed_layers(self, gb: GBuffer) -> list[str]:
        """The layers stored as "previous" (those the enabled miss tests read); raise if absent."""
        rs = self.reproject_settings
        need = ["hit"] + [k for k, on in (("depth", rs.depth), ("normal", rs.normal),
                                          ("object_id", rs.object_id)) if on]
        for k in need:
            if getattr(gb, k) is None:
                raise SettingsError(f"ReprojectionCache: the G-buffer lacks {k!r}, which the "
                                    f"{k} test of its ReprojectSettings needs (or switch it off)")
        return need

    def _layer_dtype(self, k: str) -> torch.dtype:
        """The dtype a stored layer is kept in: floats in the geometry dtype, ids int32, hits bool."""
        return torch.bool if k == "hit" else torch.int32 if k == "object_id" else _geometry_dtype(self.dtype)

    def _split_layers(self, gb: GBuffer, need: list[str]) -> tuple[dict[str, torch.Tensor], list[str]]:
        """The layers to keep by reference (already contiguous and of the stored dtype, and
        ``copy_previous`` off) and the names of those to copy (converted)."""
        lent, copied = {}, []
        for k in need:
            t = getattr(gb, k)
            if not self.copy_previous and t.dtype == self._layer_dtype(k) and t.is_contiguous():
                lent[k] = t
            else:
                copied.append(k)
        return lent, copied

    def _keep_previous(self, lent: dict[str, torch.Tensor], copies: dict[str, torch.Tensor]) -> None:
        self._prev = GBuffer(**lent, **copies)
        self._lent = [(k, t, t._version) for k, t in lent.items()]

    def _check_lent(self) -> None:
        """Raise if a torch in-place operation changed a previous-frame layer the cache holds."""
        for k, t, version in self._lent:
            if t._version != version:
                raise StaleInputError(
                    f"ReprojectionCache: the previous frame's G-buffer layer {k!r} was modified in place "
                    f"after it was passed in (the cache keeps a reference to it, not a copy); render each "
                    f"frame into new tensors, or build the cache with copy_previous=True")

    def _layer_buffers(self, which: int, gb: GBuffer, names: list[str]) -> dict[str, torch.Tensor]:
        """Preallocated buffers of set ``which`` for the layers ``names`` (dtypes as
        :meth:`_layer_dtype`; ``"slope"``: the depth-slope map of the compiled kernel)."""
        bufs = self._prev_sets[which]
        for k in names:
            t = gb.depth if k == "slope" else getattr(gb, k)
            dt = self._layer_dtype("depth" if k == "slope" else k)
            buf = bufs.get(k)
            if buf is None or buf.shape != t.shape or buf.dtype != dt or buf.device != t.device:
                bufs[k] = torch.empty(t.shape, dtype=dt, device=t.device)
        return bufs

    def _store_previous(self, gb: GBuffer) -> None:
        need = self._needed_layers(gb)
        nxt = 1 - self._prev_set
        lent, copied = self._split_layers(gb, need)
        rs = self.reproject_settings
        slope = rs.depth_slope * (1.0 if rs.filter == "bilinear" else 0.5)
        with_slope = "depth" in need and slope > 0
        bufs = self._layer_buffers(nxt, gb, copied + (["slope"] if with_slope else []))
        for k in copied:
            bufs[k].copy_(getattr(gb, k))
        self._prev_set = nxt
        self._keep_previous(lent, {k: bufs[k] for k in copied})
        # the previous depth's slope map for the compiled kernel, made once per frame (its sign
        # bit carries the previous hits when the background test reads them)
        self._prev_slope, self._prev_slope_hit = None, False
        z = self._prev.depth if with_slope else None
        if z is not None and z.dtype in (torch.float32, torch.float64) and _native_ok(z):
            ids = self._prev.object_id if "object_id" in need else None
            hit = self._prev.hit if rs.background else None
            self._prev_slope = kernels.slope_map(z, ids, slope, bufs["slope"], hit=hit)
            self._prev_slope_hit = hit is not None


# ---------------------------------------------------------------------------------- module
class Accumulator(nn.Module):
    """``nn.Module`` holding :class:`AccumulateSettings`; ``forward(...) == accumulate(..., settings)``."""

    def __init__(self, settings: AccumulateSettings | None = None, **kwargs):
        super().__init__()
        if settings is not None and kwargs:
            raise SettingsError("Accumulator: pass either settings or keyword fields, not both")
        self.settings = settings if settings is not None else settings_from(AccumulateSettings, kwargs)

    def forward(self, sample: torch.Tensor, history: Accumulation | None, valid: torch.Tensor | None,
                motion: torch.Tensor | None = None, alpha=None) -> Accumulation:
        return accumulate(sample, history, valid, self.settings, motion, alpha)

    def extra_repr(self) -> str:
        return repr(self.settings)
