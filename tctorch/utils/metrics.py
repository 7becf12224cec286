"""Error measures between images and temporal-stability measures of image sequences.

API summary (images ``(B, C, H, W)`` float, any units unless a data range is asked for; masks
``(B, 1, H, W)`` bool, True at the pixels that count):

* ``mse(pred, target, mask=None, reduction="mean")``, ``rmse(...)``
* ``psnr(pred, target, mask=None, data_range=1.0, reduction="mean")`` — dB; ``+inf`` when equal
* ``ssim(pred, target, mask=None, data_range=1.0, window_size=11, reduction="mean")`` — kornia's
  Gaussian-window SSIM map (sigma 1.5, reflect padding) averaged over the valid pixels
* ``mean_abs_error(pred, target, mask=None, reduction="mean")`` — mean ``|pred - target|``
* ``misclassified_fraction(pred, truth, mask=None, reduction="mean")`` — fraction of pixels where
  a visibility in [0, 1], rounded (``>= 0.5`` is 1), differs from a binary truth
* ``edge_band(truth, hit, width=2)`` — the hit pixels within ``width`` px of an edge of a binary
  image (a shadow edge), as a mask for the two measures above
* ``temporal_flicker(frames, mask=None, reference=None, reduction="mean")`` — mean
  ``|f_t - f_{t-1}|`` over consecutive frames (with ``reference``: only the change the reference
  does not have, ``|(f_t - f_{t-1}) - (g_t - g_{t-1})|``)
* ``warped_flicker(frames, warped_previous, valid=None, reduction="mean")`` — mean
  ``|f_t - warp(f_{t-1})|``: the previous frame moved to the current one first (precomputed warped
  frames, or a function that warps, e.g. built on :func:`tctorch.core.reproject.reproject`)

``reduction="mean"`` gives one 0-dim tensor pooled over the whole batch (every valid pixel and
channel weighs the same; PSNR is that of the pooled MSE); ``"none"`` gives one value per image
(per frame pair for the flicker measures). An image (or pair) with no valid pixel raises
:class:`ShapeError`: its error is undefined, and a silent 0 or NaN would skew an average.

Inputs must be finite at valid pixels (:class:`NonFiniteError` otherwise); what invalid pixels
hold (0, +inf, NaN) never reaches the result. float16/bfloat16 inputs are computed in float32 and
give float32. All measures are differentiable w.r.t. ``pred`` / ``frames`` (``rmse`` and
``psnr`` have an infinite gradient where the error is exactly 0).

>>> x = torch.zeros(2, 3, 16, 16)
>>> psnr(x + 0.1, x).item()
20.0
>>> temporal_flicker(torch.arange(3.0).view(3, 1, 1, 1).expand(3, 3, 4, 4)).item()
1.0
"""

from __future__ import annotations

from collections.abc import Callable

import kornia
import torch

from ..core import window
from ..core.checks import check_dtype, check_finite, check_float, check_int, check_range, check_same_device, check_shape
from ..core.errors import DTypeError, SettingsError, ShapeError

__all__ = ["SSIM_SIGMA", "SSIM_EPS", "REDUCTIONS", "BINARY_THRESHOLD", "mse", "rmse", "psnr", "ssim", "mean_abs_error",
           "misclassified_fraction", "edge_band", "temporal_flicker", "warped_flicker"]

SSIM_SIGMA = 1.5  # Gaussian window sigma of kornia.metrics.ssim (fixed there; Wang et al. 2004)
SSIM_EPS = 0.0  # kornia's denominator guard; c1, c2 > 0 already keep it positive, and eps biases flat images
REDUCTIONS = ("mean", "none")

Warp = Callable[[int, torch.Tensor], "tuple[torch.Tensor, torch.Tensor | None]"]


# ---------------------------------------------------------------------------------- helpers
def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """Sums over a megapixel overflow float16 and lose digits in bfloat16: compute in >= float32."""
    return torch.promote_types(dtype, torch.float32)


def _check_reduction(reduction: str) -> str:
    if reduction not in REDUCTIONS:
        raise SettingsError(f"reduction: expected one of {REDUCTIONS}, got {reduction!r}")
    return reduction


def _check_pair(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
                names=("pred", "target"), lead="B") -> dict[str, int]:
    """Validate two same-shaped ``(N, C, H, W)`` float images and an optional ``(N, 1, H, W)`` mask."""
    a, b = names
    check_float(pred, a)
    check_float(target, b)
    d = check_shape(pred, [lead, "C", "H", "W"], a)
    check_shape(target, [lead, "C", "H", "W"], b, d)
    if pred.dtype != target.dtype:
        raise DTypeError(f"{b}: expected dtype {pred.dtype} like {a}, got {target.dtype}")
    if mask is not None:
        check_dtype(mask, [torch.bool], "mask")
        check_shape(mask, [lead, 1, "H", "W"], "mask", d)
    check_same_device((a, pred), (b, target), ("mask", mask))
    if min(d.values()) == 0:
        raise ShapeError(f"{a}: expected a non-empty ({lead}, C, H, W) image, got {tuple(pred.shape)}")
    check_finite(pred, a, mask)
    check_finite(target, b, mask)
    return d


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None, reduction: str, what: str) -> torch.Tensor:
    """Mean of ``x (N, C, H, W)`` over the pixels where ``mask (N, 1, H, W)`` holds, pooled or per image.

    ``x`` at invalid pixels is ignored (``torch.where``, so a NaN or Inf there cannot leak).
    """
    n, c = x.shape[:2]
    if mask is None:
        return x.mean() if reduction == "mean" else x.reshape(n, -1).mean(1)
    x = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    count = mask.reshape(n, -1).sum(1)
    if reduction == "mean":
        total = int(count.sum())
        if total == 0:
            raise ShapeError(f"mask: no valid pixel in the whole batch; {what} is undefined")
        return x.sum() / (total * c)
    if bool((count == 0).any()):
        empty = torch.nonzero(count == 0).flatten().tolist()
        raise ShapeError(f"mask: images {empty} have no valid pixel; their {what} is undefined")
    return x.reshape(n, -1).sum(1) / (count.to(x.dtype) * c)


# ---------------------------------------------------------------------------- image measures
def mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
        reduction: str = "mean") -> torch.Tensor:
    """Mean squared error over valid pixels and channels.

    Args:
        pred, target: ``(B, C, H, W)`` float, same dtype and device, any units; finite at valid
            pixels (anything elsewhere).
        mask: optional ``(B, 1, H, W)`` bool, True at the pixels that count (default: all).
        reduction: ``"mean"`` (0-dim, pooled over the batch) or ``"none"`` (``(B,)``, per image).
    Returns:
        squared units of the input; dtype of the input (float32 for half inputs).

    >>> mse(torch.ones(1, 1, 2, 2), torch.zeros(1, 1, 2, 2), torch.tensor([[[[True, False], [False, False]]]])).item()
    1.0
    """
    _check_reduction(reduction)
    _check_pair(pred, target, mask)
    dt = _compute_dtype(pred.dtype)
    d = pred.to(dt) - target.to(dt)
    return _masked_mean(d * d, mask, reduction, "MSE")


def rmse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
         reduction: str = "mean") -> torch.Tensor:
    """Root of :func:`mse` (pooled: the root of the pooled MSE), in the units of the input.

    >>> rmse(torch.full((2, 3, 4, 4), 3.0), torch.ones(2, 3, 4, 4), reduction="none").tolist()
    [2.0, 2.0]
    """
    return mse(pred, target, mask, reduction).sqrt()


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
         data_range: float = 1.0, reduction: str = "mean") -> torch.Tensor:
    """Peak signal-to-noise ratio ``10 log10(data_range^2 / MSE)`` in dB.

    Args:
        pred, target, mask, reduction: as :func:`mse` (pooled: the PSNR of the pooled MSE).
        data_range: the peak value L, ``> 0``, in the units of the images (1 for [0, 1] images).
    Returns:
        dB, 0-dim or ``(B,)``; ``+inf`` where the images are equal at every valid pixel.
    """
    r = check_range(data_range, "data_range", lo=0.0, lo_open=True)
    e = mse(pred, target, mask, reduction)
    return 10.0 * torch.log10(r * r / e)


def ssim(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
         data_range: float = 1.0, window_size: int = 11, reduction: str = "mean") -> torch.Tensor:
    """Structural similarity: ``kornia.metrics.ssim``'s map averaged over valid pixels and channels.

    The map uses a sampled Gaussian window (sigma 1.5, ``window_size`` taps, odd), reflect
    padding at the image border, ``c1 = (0.01 L)^2``, ``c2 = (0.03 L)^2`` with ``L = data_range``
    (Wang et al. 2004). With a mask, invalid pixels are set to 0 in both images before filtering
    (so whatever they held, NaN included, the windows of nearby valid pixels see equal values
    there), and the map is averaged over the valid pixels only.

    Args:
        pred, target: ``(B, C, H, W)`` float, ``H, W > window_size // 2``.
        mask, reduction: as :func:`mse`.
        data_range: L, ``> 0``.
        window_size: odd int >= 3.
    Returns:
        unitless, in [-1, 1], 1 for equal images; 0-dim or ``(B,)``.
    """
    _check_reduction(reduction)
    r = check_range(data_range, "data_range", lo=0.0, lo_open=True)
    if isinstance(window_size, bool) or not isinstance(window_size, int) or window_size < 3 or window_size % 2 == 0:
        raise SettingsError(f"window_size: expected an odd int >= 3, got {window_size!r}")
    d = _check_pair(pred, target, mask)
    if min(d["H"], d["W"]) <= window_size // 2:
        raise ShapeError(f"pred: expected H, W > window_size // 2 = {window_size // 2} (reflect padding), "
                         f"got {tuple(pred.shape)}")
    dt = _compute_dtype(pred.dtype)
    a, b = pred.to(dt), target.to(dt)
    if mask is not None:  # invalid pixels may hold NaN/Inf; the windows must not read them
        zero = torch.zeros((), dtype=dt, device=a.device)
        a, b = torch.where(mask, a, zero), torch.where(mask, b, zero)
    m = kornia.metrics.ssim(a, b, window_size, max_val=r, eps=SSIM_EPS)
    return _masked_mean(m, mask, reduction, "SSIM")


# ------------------------------------------------------------------------ binary-image measures
def mean_abs_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
                   reduction: str = "mean") -> torch.Tensor:
    """Mean absolute error ``mean |pred - target|`` over valid pixels and channels.

    Args:
        pred, target: ``(B, C, H, W)`` float, same units, same dtype.
        mask: optional ``(B, 1, H, W)`` bool.
        reduction: ``"mean"`` (0-dim) or ``"none"`` (``(B,)``).
    Returns:
        units of the input.

    >>> mean_abs_error(torch.zeros(1, 1, 2, 2), torch.ones(1, 1, 2, 2)).item()
    1.0
    """
    _check_reduction(reduction)
    _check_pair(pred, target, mask)
    dt = _compute_dtype(pred.dtype)
    return _masked_mean((pred.to(dt) - target.to(dt)).abs(), mask, reduction, "mean absolute error")


BINARY_THRESHOLD = 0.5  # a visibility at or above it rounds to 1 (round half up, not torch's half to even)


def misclassified_fraction(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor | None = None,
                           reduction: str = "mean") -> torch.Tensor:
    """Fraction of valid pixels where ``round(pred) != truth`` (``pred >= 0.5`` rounds to 1).

    Args:
        pred: ``(B, C, H, W)`` float, e.g. a shadow in [0, 1].
        truth: ``(B, C, H, W)`` float of the same dtype, holding 0 or 1 (a binary truth; other
            values count as 0 below 0.5, 1 above).
        mask: optional ``(B, 1, H, W)`` bool.
        reduction: ``"mean"`` (0-dim) or ``"none"`` (``(B,)``).
    Returns:
        a fraction in [0, 1] (float32, or float64 for float64 input); not differentiable.

    >>> misclassified_fraction(torch.tensor([0.2, 0.5, 0.7, 0.4]).view(1, 1, 1, 4), torch.ones(1, 1, 1, 4)).item()
    0.5
    """
    _check_reduction(reduction)
    _check_pair(pred, truth, mask, ("pred", "truth"))
    dt = _compute_dtype(pred.dtype)
    wrong = ((pred >= BINARY_THRESHOLD) != (truth >= BINARY_THRESHOLD)).to(dt)
    return _masked_mean(wrong, mask, reduction, "misclassified fraction")


def edge_band(truth: torch.Tensor, hit: torch.Tensor | None = None, width: int = 2) -> torch.Tensor:
    """The hit pixels within ``width`` px (max-norm) of an edge of a binary image.

    An edge pixel is a hit pixel with a 4-neighbour that is also hit and has the other value
    (``truth >= 0.5`` differs): both sides of a shadow edge. Background boundaries are not edges.

    Args:
        truth: ``(B, 1, H, W)`` float (0 / 1, e.g. ray-traced visibility).
        hit: optional ``(B, 1, H, W)`` bool, the pixels that count (default all).
        width: pixels, ``>= 0`` (0: the edge pixels only).
    Returns:
        ``(B, 1, H, W)`` bool.

    >>> t = torch.zeros(1, 1, 1, 8); t[..., 4:] = 1
    >>> edge_band(t, width=1)[0, 0, 0].tolist()
    [False, False, True, True, True, True, False, False]
    """
    check_float(truth, "truth")
    d = check_shape(truth, ["B", 1, "H", "W"], "truth")
    width = check_int(width, "width", lo=0)
    if hit is None:
        hit = torch.ones(truth.shape, dtype=torch.bool, device=truth.device)
    check_dtype(hit, [torch.bool], "hit")
    check_shape(hit, [d["B"], 1, d["H"], d["W"]], "hit")
    check_same_device(("truth", truth), ("hit", hit))
    lit = truth >= BINARY_THRESHOLD
    edge = torch.zeros_like(hit)
    for dy, dx in ((0, 1), (1, 0)):
        h, w = d["H"] - dy, d["W"] - dx
        if h <= 0 or w <= 0:
            continue
        pair = (lit[..., :h, :w] != lit[..., dy:, dx:]) & hit[..., :h, :w] & hit[..., dy:, dx:]
        edge[..., :h, :w] |= pair
        edge[..., dy:, dx:] |= pair
    if width > 0 and edge.numel():
        edge = window.dilate(edge, width)
    return edge & hit


# ------------------------------------------------------------------------ temporal measures
def temporal_flicker(frames: torch.Tensor, mask: torch.Tensor | None = None,
                     reference: torch.Tensor | None = None, reduction: str = "mean") -> torch.Tensor:
    """Mean absolute frame-to-frame change, ``mean |f_t - f_{t-1}|`` over ``t = 1 .. T-1``.

    Without motion compensation: for a static camera and scene it is the flicker itself; for a
    moving one it also counts real motion (pass ``reference``, or use :func:`warped_flicker`).

    Args:
        frames: ``(T, C, H, W)`` float, ``T >= 2`` consecutive frames, any units.
        mask: optional ``(T, 1, H, W)`` bool; a pixel counts in pair ``(t-1, t)`` when valid in both.
        reference: optional ``(T, C, H, W)``, the ground-truth sequence: then the measure is
            ``mean |(f_t - f_{t-1}) - (g_t - g_{t-1})|``, the change the reference does not have.
        reduction: ``"mean"`` (0-dim, pooled over all pairs) or ``"none"`` (``(T-1,)``, per pair).
    Returns:
        units of the input; dtype of the input (float32 for half inputs).
    """
    _check_reduction(reduction)
    if reference is None:
        check_float(frames, "frames")
        d = check_shape(frames, ["T", "C", "H", "W"], "frames")
        if mask is not None:
            check_dtype(mask, [torch.bool], "mask")
            check_shape(mask, ["T", 1, "H", "W"], "mask", d)
        check_same_device(("frames", frames), ("mask", mask))
        if min(d.values()) == 0:
            raise ShapeError(f"frames: expected a non-empty (T, C, H, W) sequence, got {tuple(frames.shape)}")
        check_finite(frames, "frames", mask)
    else:
        d = _check_pair(frames, reference, mask, ("frames", "reference"), "T")
    if d["T"] < 2:
        raise ShapeError(f"frames: expected T >= 2 frames, got {tuple(frames.shape)}")
    dt = _compute_dtype(frames.dtype)
    f = frames.to(dt)
    change = f[1:] - f[:-1]
    if reference is not None:
        g = reference.to(dt)
        change = change - (g[1:] - g[:-1])
    pair_mask = None if mask is None else mask[1:] & mask[:-1]
    return _masked_mean(change.abs(), pair_mask, reduction, "flicker")


def warped_flicker(frames: torch.Tensor, warped_previous: torch.Tensor | Warp,
                   valid: torch.Tensor | None = None, reduction: str = "mean") -> torch.Tensor:
    """Mean absolute change after motion compensation, ``mean |f_t - warp_t(f_{t-1})|``.

    Args:
        frames: ``(T, C, H, W)`` float, ``T >= 2`` consecutive frames.
        warped_previous: either ``(T-1, C, H, W)`` float, entry ``t-1`` being frame ``t-1``
            resampled at frame ``t``'s pixels; or a function ``warp(t, previous)`` called for
            ``t = 1 .. T-1`` with ``previous = frames[t-1:t]`` ``(1, C, H, W)`` that returns
            ``(warped (1, C, H, W), valid (1, 1, H, W) bool or None)`` — e.g. the ``values``
            and ``valid`` of ``tctorch.core.reproject.reproject(previous, gb[t], gb[t - 1])``.
            The gradient flows to ``frames`` if the function is differentiable.
        valid: with precomputed frames, optional ``(T-1, 1, H, W)`` bool, True where the warp
            found the pixel in the previous frame (cache hits); ignored pixels may hold anything.
            With a function the validity comes from its return value; passing both raises.
        reduction: ``"mean"`` (0-dim, pooled) or ``"none"`` (``(T-1,)``, per pair).
    Returns:
        units of the input; dtype of the input (float32 for half inputs).
    """
    _check_reduction(reduction)
    check_float(frames, "frames")
    d = check_shape(frames, ["T", "C", "H", "W"], "frames")
    if d["T"] < 2:
        raise ShapeError(f"frames: expected T >= 2 frames, got {tuple(frames.shape)}")
    if callable(warped_previous) and not isinstance(warped_previous, torch.Tensor):
        if valid is not None:
            raise SettingsError("valid: pass it only with precomputed warped frames; the warp function returns it")
        ws, vs = [], []
        for t in range(1, d["T"]):
            out = warped_previous(t, frames[t - 1:t])
            if not (isinstance(out, tuple) and len(out) == 2):
                raise DTypeError(f"warped_previous({t}, ...): expected a (warped, valid) tuple, "
                                 f"got {type(out).__name__}")
            w, v = out
            check_shape(w, [1, d["C"], d["H"], d["W"]], f"warped_previous({t}, ...)[0]")
            ws.append(w)
            vs.append(torch.ones(1, 1, d["H"], d["W"], dtype=torch.bool, device=frames.device) if v is None else v)
        warped = torch.cat(ws)
        for i, v in enumerate(vs):
            check_dtype(v, [torch.bool], f"warped_previous({i + 1}, ...)[1]")
            check_shape(v, [1, 1, d["H"], d["W"]], f"warped_previous({i + 1}, ...)[1]")
        valid = torch.cat(vs)
    else:
        warped = warped_previous
        check_shape(warped, ["T-1", d["C"], d["H"], d["W"]], "warped_previous")
        if warped.shape[0] != d["T"] - 1:
            raise ShapeError(f"warped_previous: expected {d['T'] - 1} frames (T - 1), got {tuple(warped.shape)}")
    _check_pair(frames[1:], warped, valid, ("frames[1:]", "warped_previous"), "T-1")
    dt = _compute_dtype(frames.dtype)
    return _masked_mean((frames[1:].to(dt) - warped.to(dt)).abs(), valid, reduction, "warped flicker")
