"""Display images of G-buffer layers for the demo report: ``(H, W, 3)`` float arrays in [0, 1].

Inputs are one frame's layers without the batch dim (``(C, H, W)`` tensors with a ``(1, H, W)``
bool hit mask); background pixels are drawn in :data:`BACKGROUND_RGB`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

MOTION_SCALE_PERCENTILE = 99.0  # flow colours saturate at this percentile of |motion| (robust to outliers)
BACKGROUND_RGB = (0.0, 0.0, 0.0)  # contact-sheet colour of background pixels


def _masked(rgb: np.ndarray, hit: np.ndarray) -> np.ndarray:
    out = np.empty_like(rgb)
    out[...] = np.asarray(BACKGROUND_RGB, dtype=rgb.dtype)
    out[hit] = rgb[hit]
    return out


def depth_rgb(depth: torch.Tensor, hit: torch.Tensor, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``(1, H, W)`` depth -> ``(H, W, 3)`` grey in [0, 1]: near white, far dark, background black."""
    d, m = depth[0].numpy(), hit[0].numpy()
    if not m.any():
        return np.zeros(d.shape + (3,))
    lo = float(d[m].min()) if lo is None else lo
    hi = float(d[m].max()) if hi is None else hi
    v = 1.0 - 0.85 * np.clip((d - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return _masked(np.repeat(v[..., None], 3, -1), m)


def normal_rgb(normal: torch.Tensor, hit: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` unit normals -> ``(H, W, 3)`` colours ``n / 2 + 1/2``, background black."""
    return _masked(np.clip(normal.permute(1, 2, 0).numpy() * 0.5 + 0.5, 0, 1), hit[0].numpy())


def albedo_rgb(albedo: torch.Tensor, hit: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` linear albedo -> ``(H, W, 3)`` display colours (gamma 2.2)."""
    return _masked(np.clip(albedo.permute(1, 2, 0).numpy(), 0, 1) ** (1 / 2.2), hit[0].numpy())


def ids_rgb(ids: torch.Tensor) -> np.ndarray:
    """``(1, H, W)`` int ids -> ``(H, W, 3)`` colours from the tab20 palette, -1 black."""
    from matplotlib import colormaps
    pal = np.asarray(colormaps["tab20"].colors)
    i = ids[0].numpy().astype(np.int64)
    out = pal[np.mod(i, len(pal))]
    out[i < 0] = BACKGROUND_RGB
    return out


def flow_rgb(motion: torch.Tensor, hit: torch.Tensor, scale: float) -> np.ndarray:
    """``(2, H, W)`` motion (pixels) -> ``(H, W, 3)``: hue = direction, saturation = |motion| / scale.

    Zero motion is white, ``|motion| >= scale`` fully saturated; background black. The hue of a
    direction is that of the colour key (:func:`flow_wheel`): +x red, +y (down in the image)
    chartreuse, -x cyan, -y violet.
    """
    from matplotlib.colors import hsv_to_rgb
    m = motion.permute(1, 2, 0).numpy().astype(np.float64)
    ang = (np.arctan2(m[..., 1], m[..., 0]) / (2 * math.pi)) % 1.0
    mag = np.clip(np.hypot(m[..., 0], m[..., 1]) / max(scale, 1e-12), 0.0, 1.0)
    rgb = hsv_to_rgb(np.stack([ang, mag, np.ones_like(ang)], -1))
    return _masked(rgb, hit[0].numpy())


def flow_wheel(size: int = 64) -> np.ndarray:
    """The colour key of :func:`flow_rgb`: ``(size, size, 3)``, motion = offset from the centre."""
    c = (np.arange(size) + 0.5 - size / 2) / (size / 2)
    x, y = np.meshgrid(c, c)
    inside = torch.from_numpy((x * x + y * y <= 1.0)[None])
    return flow_rgb(torch.from_numpy(np.stack([x, y])), inside, 1.0)


def grey_rgb(x: torch.Tensor, hit: torch.Tensor) -> np.ndarray:
    """``(1, H, W)`` values in [0, 1] -> ``(H, W, 3)`` grey, background black."""
    v = np.clip(x[0].numpy(), 0, 1)
    return _masked(np.repeat(v[..., None], 3, -1), hit[0].numpy())


def motion_scale(motion: torch.Tensor, hit: torch.Tensor) -> float:
    """A robust colour scale: the ``MOTION_SCALE_PERCENTILE`` of ``|motion|`` over hit pixels."""
    mag = torch.linalg.vector_norm(motion, dim=1, keepdim=True)[hit]
    return float(np.percentile(mag.numpy(), MOTION_SCALE_PERCENTILE)) if mag.numel() else 1.0


__all__ = ["BACKGROUND_RGB", "MOTION_SCALE_PERCENTILE", "albedo_rgb", "depth_rgb", "flow_rgb", "flow_wheel",
           "grey_rgb", "ids_rgb", "motion_scale", "normal_rgb"]
