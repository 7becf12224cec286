"""Square-window filters of images by shifted elementwise passes (min, max, dilation).

torch's ``max_pool2d`` with stride 1 is slow on the CPU for these small windows (it is written for
strided pooling); the same values come from a few shifted ``minimum`` / ``maximum`` / ``|`` passes
over whole images, which run at memory speed. Every filter here is clipped at the image border
(out-of-image pixels take no part), as ``max_pool2d(x, 2 r + 1, 1, r)`` is.

* :func:`min_filter` / :func:`max_filter`: ``(B, C, H, W)`` float, the minimum / maximum over each
  ``(2 r + 1)^2`` square.
* :func:`dilate`: ``(..., H, W)`` bool, True where any pixel of the ``(2 r + 1)^2`` square is.
* :func:`masked_mean`: ``(B, C, H, W)`` float, the mean over the masked pixels of each square (a box
  filter by ``avg_pool2d``, whose row-major sum the compiled kernels repeat).
"""

from __future__ import annotations

import math

import torch

__all__ = ["min_filter", "max_filter", "dilate", "masked_mean"]


def min_filter(x: torch.Tensor, r: int) -> torch.Tensor:
    """``(B, C, H, W)`` float -> the minimum over each ``(2 r + 1)^2`` square (clipped at the image border),
    as two 1-D passes, each of ``log2(2 r + 1) + 1`` shifted minima (windows doubled, then two
    overlapping ones): the same values as ``-max_pool2d(-x, 2 r + 1, 1, r)`` (NaN propagates), in
    ``x``'s dtype and units."""
    n = 2 * r + 1
    for dim in (3, 2):
        size = x.shape[dim]
        y = torch.nn.functional.pad(x, (r, r, 0, 0) if dim == 3 else (0, 0, r, r), value=math.inf)
        w = 1  # y[i] = min of the padded x over [i, i + w)
        while 2 * w <= n:
            y = torch.minimum(y.narrow(dim, 0, y.shape[dim] - w), y.narrow(dim, w, y.shape[dim] - w))
            w *= 2
        x = torch.minimum(y.narrow(dim, 0, size), y.narrow(dim, n - w, size))
    return x


def max_filter(x: torch.Tensor, r: int) -> torch.Tensor:
    """``(B, C, H, W)`` float -> the maximum over each ``(2 r + 1)^2`` square (clipped at the border):
    ``max_pool2d(x, 2 r + 1, 1, r)``'s values."""
    return -min_filter(-x, r)


def dilate(mask: torch.Tensor, r: int = 1) -> torch.Tensor:
    """``(..., H, W)`` bool dilated by a ``(2 r + 1)^2`` square, ``r >= 0``: True where any pixel of the
    square around it (clipped at the border) is True; two passes of ``r`` shifted ORs each."""
    out = mask
    for dim in (-1, -2):
        src, out = out, out.clone()
        n = src.shape[dim]
        for s in range(1, min(r, n - 1) + 1):
            out.narrow(dim, s, n - s).logical_or_(src.narrow(dim, 0, n - s))
            out.narrow(dim, 0, n - s).logical_or_(src.narrow(dim, s, n - s))
    return out


def masked_mean(x: torch.Tensor, mask: torch.Tensor, r: int) -> torch.Tensor:
    """``(B, C, H, W)`` float, any units -> the mean of ``x`` over the pixels of each ``(2 r + 1)^2`` square where
    ``mask`` ``(B, 1, H, W)`` bool is True (0 where none is; ``r = 0``: ``x`` at the mask, 0 elsewhere): two
    ``avg_pool2d`` box sums (zero padding counted, so the ratio is over the window's masked pixels in the
    image), their quotient."""
    if r == 0:
        return torch.where(mask, x, 0.0)
    k = 2 * r + 1
    num = torch.nn.functional.avg_pool2d(torch.where(mask, x, 0.0), k, 1, r, count_include_pad=True)
    den = torch.nn.functional.avg_pool2d(mask.to(x.dtype), k, 1, r, count_include_pad=True)
    return torch.where(den > 0, num / torch.where(den > 0, den, 1.0), 0.0)
