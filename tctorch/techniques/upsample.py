"""Spatio-temporal upsampling (Herzog, Eisemann, Myszkowski, Seidel, I3D 2010).

Shade at low resolution, upsample guided by the full-resolution G-buffer, and combine with a
full-resolution temporal cache; the low-resolution sampling pattern shifts every frame, so that
where the scene holds still every full-resolution pixel receives its own exact sample once per
``factor ** 2`` frames and the image converges to full-resolution shading.

* :func:`joint_bilateral_upsample` (Kopf, Cohen, Lischinski, Uyttendaele 2007) — each
  full-resolution pixel ``p`` is the normalised sum of the ``taps x taps`` low-resolution samples
  ``q`` nearest to it, weighted by a Gaussian of the distance from ``p`` to the *real* position of
  ``q`` (taken from both cameras' jitter, so a shifted low-resolution phase is handled exactly), by a
  Gaussian of the relative depth difference ``(z_q - z_p) / z_p``, an exponential of ``-(1 - n_p .
  n_q)`` and by object-id equality. :class:`JointBilateralUpsample` is its ``nn.Module``.
* :class:`SpatioTemporalUpsampler` — the frame-protocol technique (``update(frame, low,
  low_guides, low_jitter)``): a full-resolution cache of exact samples, reprojected through the
  frame's shared taps, a temporal gradient of each new sample against the cache at its pixel, and
  a per-pixel blend between the cached (temporal) and the joint-bilateral (spatial) estimate.
* :func:`sample_phase`, :func:`phase_jitter`, :func:`low_camera` — the cycling low-resolution
  phase: which full-resolution pixel of every ``factor x factor`` block frame ``k`` samples, and the
  low-resolution camera that renders it.

How the filter is evaluated: the full-resolution pixels are grouped in blocks of ``factor x
factor`` that share one ``taps x taps`` window of low-resolution samples (the block boundaries are
shifted by the phase so that each pixel's window is exactly its nearest samples), and the guides
are rearranged into ``factor x factor`` phase planes of one pixel per block. Every tap is then a
shifted low-resolution image broadcast over the planes, so the weights of all taps are computed at
once with no gather, in float arithmetic only (class tests as ``1 - d^2`` of integer-valued floats),
over bands of block rows small enough to stay in cache. Before ``exp``, each pixel's log weights are
shifted so that its best tap of its own class weighs exactly 1: no underflow, and a pixel with no
such tap (weight sum 0) is recognised and falls back to the spatial weights. That torch code is
the reference, and the path taken where ``low`` requires grad, is not on the CPU or holds a value
that is not finite; otherwise one compiled kernel computes the same weights per pixel
(:func:`tctorch.core.kernels.joint_bilateral`; equal within float rounding, tested).

Temporal weighting (the mapping from gradient to weight is not published; this one is chosen):
the gradient at a new sample is the relative change ``|s - h| / max(|s|, |h|, floor)`` (max over
channels) against the cache ``h`` at its pixel, mapped to ``lambda = min(1, gradient /
gradient_scale)`` (A-SVGF's linear ramp: no change keeps the history fully — needed for exact
convergence — and a change of ``gradient_scale`` or more hands the pixel to the spatial
estimate). ``lambda`` is spread to every pixel by the same joint-bilateral weights (a normalised
convolution over the samples whose pixel had a history) and smoothed over time by a decaying
maximum, ``G = max(lambda, gradient_decay * G_reprojected)``: a change takes effect at once and
is released over a few frames, so an oscillating change does not toggle the blend. Each pixel's
confidence ``c`` in its cache is 1 where a new sample lands, ``min(c_reprojected, 1 - G)``
elsewhere (capped by the change since its last sample, not compounded frame after frame) and 0 at
a cache miss; the cache travels premultiplied by ``c``, so a bilinear fetch next to pixels without
history returns the sampled value with part confidence. The reprojection misses at every background
pixel (it has no surface to test), but where the view holds still (both cameras given and equal in
intrinsics, pose and jitter; without cameras, a still motion field) a pixel that is background in
both frames looks along the same ray, and keeps its own pixel's history: a still view converges at
background pixels too, also in gaps thinner than the low-resolution grid, whose windows hold no
background sample for the spatial estimate.

The blend between the two estimates weighs each by its error, measured every frame where the truth
is known, at the new samples: the cache's squared error ``e_c = |s - h|^2`` (mean over channels; these
pixels were sampled ``factor ** 2`` frames ago, so this is the oldest part of the cache, with the
blur of every bilinear fetch since and the shading's change since), and the spatial estimate's
``e_s = spatial_error_scale |s - s'|^2``, where ``s'`` is the joint-bilateral mean of the sample's 8
neighbours with the sample itself left out (the interpolation error at the sample spacing). One
sample's squared difference is a one-degree-of-freedom estimate, so both are averaged over
``error_window x error_window`` samples, then spread to every pixel by the joint-bilateral weights
(a normalised convolution over the samples that have both). The cache's weight is ``w = 1 / (1 +
(e_c / e_s) ^ error_power)``: the estimate with the smaller error wins, and with ``error_power`` 2
more sharply than inverse-variance weighting (power 1), because the two errors are not independent
(both miss the detail between the samples), so a mixture gains less than independence promises.
This is why a fixed rule cannot serve both kinds of signal: on fine texture the cache is far
better than any interpolation of samples ``factor`` pixels apart, while on smooth shading
interpolation is nearly exact and the cache's resampling blur and staleness dominate. ``w`` is 1
where nothing was measured (the cache is trusted, as in a still view), where the cache's error is
0 (a still view converges exactly) and at the new samples' own pixels. The output is
``lerp(spatial, cache, w min(1, c / coverage))``: disocclusions fall back to the spatial estimate,
and a cache value fetched from samples at most a pixel away counts as covered.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cache

import torch
from torch import nn

from ..core import kernels
from ..core.camera import Camera, pixel_to_ndc
from ..core.checks import (
    any_true,
    check_bool,
    check_finite_sample,
    check_float,
    check_int,
    check_range,
    check_same_device,
    check_shape,
    resolve_settings,
)
from ..core.errors import DTypeError, SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectionTaps, ReprojectSettings, fetch, identity_elements

__all__ = [
    "JointBilateralSettings", "joint_bilateral_upsample", "joint_bilateral_weights", "JointBilateralUpsample",
    "nearest_upsample", "resize_upsample", "sample_phases", "sample_phase", "phase_jitter", "low_camera",
    "SpatioTemporalSettings", "SpatioTemporalUpsampler",
]

OUTSIDE_CLASS = -2  # class of the padding beyond the low-resolution image: matches no pixel (ids are >= -1)
BAND_ELEMENTS = 1 << 20  # (tap, pixel) pairs per band: the band's work tensors stay in a core's cache
PHASE_TOLERANCE = 1e-6  # px: how far a sample may sit from a full-resolution pixel centre to count as on it
LOG_WEIGHT_RANGE = 1e4  # log weights are clamped to [-this, 0] before the per-pixel shift (weights
#                        below exp(-this) are zero to any precision)
VARIANCE_FLOOR = 1e-10  # squared shading units: a spatial estimate below this error counts as exact
GRADIENT_FLOOR = 1e-2  # shading units: the relative gradient's denominator floor (dark pixels don't explode)


# ----------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class JointBilateralSettings:
    """Weights of :func:`joint_bilateral_upsample` (Kopf et al. 2007's Gaussian space and range terms)."""

    taps: int = 2  # k >= 2: each pixel reads its k x k nearest low-resolution samples (2: the enclosing cell)
    sigma_spatial: float = 0.5  # Gaussian of the distance to each sample, low-resolution pixels
    sigma_depth: float = 0.02  # Gaussian of |z_q - z_p| / z_p (relative depth difference)
    sigma_normal: float = 0.1  # scale of exp(-(1 - n_p . n_q) / sigma): 0.39 at 25 degrees, 0.05 at 45
    depth: bool = True  # use the depth term (both guides need ``depth``)
    normal: bool = True  # use the normal term (both guides need ``normal``)
    object_id: bool = True  # weight 0 across object ids (both guides need ``object_id``); hit/background always

    def __post_init__(self):
        check_int(self.taps, "taps", 2, 8)  # >= 2: every window holds a sample inside the image
        check_range(self.sigma_spatial, "sigma_spatial", 0.0, lo_open=True)
        check_range(self.sigma_depth, "sigma_depth", 0.0, lo_open=True)
        check_range(self.sigma_normal, "sigma_normal", 0.0, lo_open=True)
        for name in ("depth", "normal", "object_id"):
            check_bool(getattr(self, name), name)


# ------------------------------------------------------------------------------------ phases
@cache
def sample_phases(factor: int) -> tuple[tuple[int, int], ...]:
    """The ``factor ** 2`` sub-pixel positions ``(row, column)`` in the order the phase cycles through.

    Greedy farthest-point order on the ``factor x factor`` torus (ties in raster order): each new
    position is as far as possible from all earlier ones, so the samples of a few consecutive
    frames are spread over the block (for factor 2: ``(0, 0), (1, 1), (0, 1), (1, 0)``).

    >>> sample_phases(2)
    ((0, 0), (1, 1), (0, 1), (1, 0))
    """
    check_int(factor, "factor", 1)
    cells = [(a, c) for a in range(factor) for c in range(factor)]
    order = [cells.pop(0)]

    def d2(p, q):
        dy = min(abs(p[0] - q[0]), factor - abs(p[0] - q[0]))
        dx = min(abs(p[1] - q[1]), factor - abs(p[1] - q[1]))
        return dy * dy + dx * dx

    while cells:
        best = max(cells, key=lambda p: (min(d2(p, q) for q in order), -cells.index(p)))
        cells.remove(best)
        order.append(best)
    return tuple(order)


def sample_phase(index: int, factor: int) -> tuple[int, int]:
    """``(row, column)`` in ``[0, factor)`` of the pixel each ``factor x factor`` block samples at frame ``index``."""
    check_int(index, "index", 0)
    p = sample_phases(factor)
    return p[index % len(p)]


def phase_jitter(phase: Sequence[int], factor: int, high_jitter=None) -> torch.Tensor:
    """Low-resolution jitter ``(B, 2)`` float64 (x, y, low-resolution pixels) that puts samples on ``phase``.

    Low-resolution pixel ``(i, j)`` then samples exactly the centre of full-resolution pixel
    ``(factor i + row, factor j + column)`` of a camera whose own jitter is ``high_jitter``
    (``(B, 2)`` or ``(2,)`` full-resolution pixels, default 0): ``x_low = (column + 0.5 + jx) /
    factor - 0.5``, in ``[-0.5, 0.5)`` (the dataset's decimated layers are ``row = column = factor // 2``).

    >>> phase_jitter((0, 1), 2).tolist()
    [[0.25, -0.25]]
    """
    check_int(factor, "factor", 1)
    if len(phase) != 2:
        raise SettingsError(f"phase: expected (row, column), got {phase!r}")
    a, c = (check_int(v, "phase", 0, factor - 1) for v in phase)
    jh = _jitter(high_jitter, None, "high_jitter")
    off = jh.new_tensor([c + 0.5, a + 0.5])
    return (off + jh) / factor - 0.5


def low_camera(camera: Camera, factor: int, phase: Sequence[int]) -> Camera:
    """The low-resolution camera of ``camera`` sampling ``phase`` (:func:`phase_jitter`).

    Same pose and field of view; intrinsics rows 0-1 divided by ``factor``; size divided by
    ``factor`` (which must divide it).
    """
    if not isinstance(camera, Camera):
        raise DTypeError(f"camera: expected a tctorch.Camera, got {type(camera).__name__}")
    check_int(factor, "factor", 1)
    if camera.width % factor or camera.height % factor:
        raise ShapeError(f"low_camera: factor {factor} must divide the image size {camera.width}x{camera.height}")
    k = camera.intrinsics.clone()
    k[:, :2] /= factor
    return Camera(k, camera.view_from_world, camera.width // factor, camera.height // factor,
                  phase_jitter(phase, factor, camera.jitter), camera.orthographic, camera.near, camera.far)


# ------------------------------------------------------------------------------ the filter
def _jitter(j, batch: int | None, name: str, size: tuple[int, int] | None = None) -> torch.Tensor:
    """``(B, 2)`` float64 jitter (pixels) from None (0), a tensor/sequence, or a Camera (its jitter)."""
    if isinstance(j, Camera):
        if size is not None and (j.height, j.width) != size:
            raise ShapeError(f"{name}: the camera is {j.width}x{j.height}, expected {size[1]}x{size[0]} "
                             f"like its image")
        j = j.jitter
    if j is None:
        return torch.zeros(batch or 1, 2, dtype=torch.float64)
    t = torch.as_tensor(j, dtype=torch.float64).cpu()
    if t.dim() == 1:
        t = t[None]
    check_shape(t, ["B", 2], name)
    if batch is not None and t.shape[0] not in (1, batch):
        raise ShapeError(f"{name}: expected a batch of 1 or {batch}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise SettingsError(f"{name}: expected finite jitter, got {t.tolist()}")
    return t.expand(batch or t.shape[0], 2)


@dataclass(frozen=True)
class _Axis:
    """How one image axis is cut into blocks sharing a window (see the module notes)."""

    pad: int  # full-resolution pixels added before the first one, so blocks start at multiples of f
    blocks: int  # number of blocks
    start: int  # low-resolution index of the first block's first tap (may be < 0)
    dist: tuple  # dist[m][t]: signed distance, low-resolution pixels, from block pixel m to tap t

    @property
    def nearest(self) -> tuple:
        """Per block pixel m, the tap of its nearest sample."""
        return tuple(min(range(len(row)), key=lambda t: abs(row[t])) for row in self.dist)


def _axis(n_high: int, f: int, k: int, jl: float, jh: float) -> _Axis:
    # full-resolution pixel I sits at u_I = (I + 0.5 + jh) / f - 0.5 - jl in low-resolution sample
    # units (sample q at u = q); its k nearest samples start at ceil(u_I - k / 2), which steps by
    # one every f pixels
    u0 = (0.5 + jh) / f - 0.5 - jl
    q0 = math.ceil(u0 - k / 2)
    first = sum(1 for i in range(f) if math.ceil(u0 + i / f - k / 2) == q0)
    pad = f - first
    blocks = -(-(pad + n_high) // f)
    dist = tuple(tuple(u0 - q0 + (m - pad) / f - t for t in range(k)) for m in range(f))
    return _Axis(pad, blocks, q0, dist)


def _required(g: GBuffer, layer: str, which: str) -> torch.Tensor:
    t = getattr(g, layer)
    if t is None:
        raise SettingsError(f"{which}: the {layer!r} layer is required by the {layer} term (or switch it off "
                            f"in JointBilateralSettings)")
    return t


def _classes(g: GBuffer, s: JointBilateralSettings, which: str, dtype) -> torch.Tensor:
    """``(B, H, W)`` float ``dtype`` holding integers: the object id (or 0) at hits, -1 at background."""
    hit = g.hit[:, 0].to(dtype)
    if s.object_id:
        ids = _required(g, "object_id", which)[:, 0].to(dtype).clamp_min_(0.0)
        return ids.add_(1.0).mul_(hit).sub_(1.0)
    return hit.sub_(1.0)


def _guides(g: GBuffer, s: JointBilateralSettings, which: str, dtype):
    """Per-pixel guide planes in ``dtype``: depth ``(B, H, W)``, normal ``(B, 3, H, W)``, class.

    Float arithmetic only (bool masks are far slower per element on the CPU): a depth that is not
    finite and positive (background: ``+inf``) becomes 0, and so does the inverse of the
    full-resolution one; non-finite normal components become 0 (background normals are 0 already).
    """
    z = n = None
    if s.depth:
        z = _required(g, "depth", which)[:, 0].to(dtype).nan_to_num(0.0, 0.0, 0.0).clamp_min_(0.0)
    if s.normal:
        n = _required(g, "normal", which).to(dtype).nan_to_num(0.0, 0.0, 0.0)
    return z, n, _classes(g, s, which, dtype)


def _check_inputs(low, low_guides, high_guides, factor):
    check_float(low, "low", allow_half=False)
    check_int(factor, "factor", 1)
    for name, g in (("low_guides", low_guides), ("high_guides", high_guides)):
        if not isinstance(g, GBuffer):
            raise DTypeError(f"{name}: expected a tctorch.GBuffer, got {type(g).__name__}")
    d = check_shape(low, ["B", "C", "h", "w"], "low")
    bl, hl, wl = low_guides.shape
    if (bl, hl, wl) != (d["B"], d["h"], d["w"]):
        raise ShapeError(f"low_guides: expected (B, h, w) = {(d['B'], d['h'], d['w'])} like low, got {(bl, hl, wl)}")
    bh, hh, wh = high_guides.shape
    if (bh, hh, wh) != (d["B"], factor * d["h"], factor * d["w"]):
        raise ShapeError(f"high_guides: expected (B, H, W) = {(d['B'], factor * d['h'], factor * d['w'])} "
                         f"(factor {factor} times low's size), got {(bh, hh, wh)}")
    check_same_device(("low", low), ("low_guides.hit", low_guides.hit), ("high_guides.hit", high_guides.hit))
    return d


def _pad_low(x: torch.Tensor, ax_y: _Axis, ax_x: _Axis, k: int, value) -> torch.Tensor:
    """Pad ``(..., h, w)`` so that every block's taps index inside it; offsets start at 0."""
    h, w = x.shape[-2:]
    py0, px0 = max(0, -ax_y.start), max(0, -ax_x.start)
    py1 = max(0, ax_y.start + ax_y.blocks + k - 1 - h)
    px1 = max(0, ax_x.start + ax_x.blocks + k - 1 - w)
    x = torch.nn.functional.pad(x, (px0, px1, py0, py1), value=value) if (py0 or py1 or px0 or px1) else x
    y0, x0 = ax_y.start + py0, ax_x.start + px0
    return x[..., y0:y0 + ax_y.blocks + k - 1, x0:x0 + ax_x.blocks + k - 1]


def _from_blocks(x: torch.Tensor, ax_y: _Axis, ax_x: _Axis, h: int, w: int) -> torch.Tensor:
    """Phase planes ``(..., f, f, By, Bx)`` to the image ``(..., H, W)`` (padding dropped; differentiable)."""
    f = len(ax_y.dist)
    n = x.dim()
    y = x.permute(*range(n - 4), n - 2, n - 4, n - 1, n - 3).reshape(*x.shape[:-4], ax_y.blocks * f,
                                                                     ax_x.blocks * f)
    return y[..., ax_y.pad:ax_y.pad + h, ax_x.pad:ax_x.pad + w]


def _phase_ranges(ax: _Axis, n: int) -> list[tuple[int, int, int]]:
    """Per block pixel ``m``: ``(b0, b1, i0)``, the blocks ``[b0, b1)`` that hold image pixels
    ``i = b f + m - pad`` inside ``[0, n)``, the first of them being ``i0``."""
    f = len(ax.dist)
    out = []
    for m in range(f):
        b0 = max(0, -(-(ax.pad - m) // f))
        b1 = min(ax.blocks, -(-(n + ax.pad - m) // f))
        out.append((b0, max(b0, b1), b0 * f + m - ax.pad))
    return out


def _to_planes(dst: torch.Tensor, src: torch.Tensor, ry, rx) -> None:
    """Copy ``src`` ``(..., H, W)`` into the phase planes ``dst`` ``(..., f, f, By, Bx)`` (padding untouched)."""
    f = len(ry)
    for my, (b0, b1, i0) in enumerate(ry):
        for mx, (c0, c1, j0) in enumerate(rx):
            if b1 > b0 and c1 > c0:
                dst[..., my, mx, b0:b1, c0:c1].copy_(src[..., i0::f, j0::f][..., :b1 - b0, :c1 - c0])


def _replicate_padding(dst: torch.Tensor, ry, rx) -> None:
    """Fill the padding entries of the phase planes ``dst`` ``(..., f, f, By, Bx)`` from the nearest
    block holding an image pixel of the same phase (padded pixels are dropped from the result; a real
    neighbour's guides keep them from needing the fallback)."""
    for my, (b0, b1, _) in enumerate(ry):
        for mx, (c0, c1, _) in enumerate(rx):
            plane = dst[..., my, mx, :, :]
            if b1 <= b0 or c1 <= c0:
                plane.fill_(0.0)  # an image smaller than a block in this phase: nothing to copy
                continue
            if b0:
                plane[..., :b0, :].copy_(plane[..., b0:b0 + 1, :].expand_as(plane[..., :b0, :]))
            if b1 < plane.shape[-2]:
                plane[..., b1:, :].copy_(plane[..., b1 - 1:b1, :].expand_as(plane[..., b1:, :]))
            if c0:
                plane[..., :, :c0].copy_(plane[..., :, c0:c0 + 1].expand_as(plane[..., :, :c0]))
            if c1 < plane.shape[-1]:
                plane[..., :, c1:].copy_(plane[..., :, c1 - 1:c1].expand_as(plane[..., :, c1:]))


def _from_planes(dst: torch.Tensor, src: torch.Tensor, ry, rx) -> None:
    """Inverse of :func:`_to_planes`: the image pixels of ``src`` ``(..., f, f, By, Bx)`` into ``dst``
    ``(..., H, W)``."""
    f = len(ry)
    for my, (b0, b1, i0) in enumerate(ry):
        for mx, (c0, c1, j0) in enumerate(rx):
            if b1 > b0 and c1 > c0:
                dst[..., i0::f, j0::f][..., :b1 - b0, :c1 - c0].copy_(src[..., my, mx, b0:b1, c0:c1])


def _high_planes(g: GBuffer, b: int, s: JointBilateralSettings, ay: _Axis, ax: _Axis, dtype, device):
    """Batch element ``b`` of the full-resolution guides in phase planes ``(f, f, By, Bx)``:
    inverse depth, normal (3), class; float arithmetic only, rules as :func:`_guides`."""
    f = len(ay.dist)
    _, h, w = g.shape
    ry, rx = _phase_ranges(ay, h), _phase_ranges(ax, w)
    # one tensor per plane: smaller allocations are served again from the heap on the next call,
    # instead of fresh pages (a first touch costs more than the arithmetic here)

    def planes(layer: torch.Tensor) -> torch.Tensor:
        p = torch.empty(*layer.shape[:-2], f, f, ay.blocks, ax.blocks, dtype=dtype, device=device)
        _to_planes(p, layer, ry, rx)
        _replicate_padding(p, ry, rx)
        return p

    z = n = None
    if s.depth:
        z = planes(_required(g, "depth", "high_guides")[b, 0]).reciprocal_().nan_to_num_(0.0, 0.0, 0.0).clamp_min_(0.0)
    if s.normal:
        n = planes(_required(g, "normal", "high_guides")[b]).nan_to_num_(0.0, 0.0, 0.0)
    hit = planes(g.hit[b, 0])
    if s.object_id:
        cls = planes(_required(g, "object_id", "high_guides")[b, 0]).clamp_min_(0.0).add_(1.0).mul_(hit).sub_(1.0)
    else:
        cls = hit.sub_(1.0)
    return z, n, cls


def _taps(x: torch.Tensor, k: int, rows: slice, bx: int) -> torch.Tensor:
    """``(K, ..., 1, 1, r, Bx)``: tap ``(ty, tx)`` of the padded low plane ``x`` for block rows ``rows``."""
    r0, r1 = rows.start, rows.stop
    t = [x[..., r0 + ty:r1 + ty, tx:tx + bx] for ty in range(k) for tx in range(k)]
    return torch.stack(t)[..., None, None, :, :]


def _exp_floor(dtype: torch.dtype) -> float:
    """A log weight below which the weight is negligible and ``exp`` still gives a normal float."""
    return math.log(torch.finfo(dtype).tiny) + 1.0


def _geometry(factor: int, s: JointBilateralSettings, jl, jh, shape, dtype, device):
    """The two axes' blocks (:class:`_Axis`) and the ``(K, f, f, 1, 1)`` log spatial weight of tap
    ``(ty, tx)`` for block pixel ``(my, mx)`` (``dtype``), for a low-resolution image of ``shape``."""
    k = s.taps
    h, w = shape
    ay = _axis(factor * h, factor, k, float(jl[1]), float(jh[1]))
    ax = _axis(factor * w, factor, k, float(jl[0]), float(jh[0]))
    dy = torch.tensor(ay.dist, dtype=torch.float64)  # (f, k)
    dx = torch.tensor(ax.dist, dtype=torch.float64)
    ls = -(dy[:, :, None, None] ** 2 + dx[None, None, :, :] ** 2) / (2 * s.sigma_spatial ** 2)  # (my, ty, mx, tx)
    return ay, ax, ls.permute(1, 3, 0, 2).reshape(k * k, factor, factor, 1, 1).to(dtype=dtype, device=device)


def _native_ok(low: torch.Tensor, s: JointBilateralSettings) -> bool:
    """True when the compiled kernel computes this call (the torch path is the reference): CPU,
    float32/float64, no gradient recorded, taps the kernel holds."""
    return (low.dtype in (torch.float32, torch.float64) and s.taps <= kernels.JBU_TAPS_MAX
            and kernels.usable(low))


def _native_upsample(low_b: torch.Tensor, i: int, factor: int, s: JointBilateralSettings, jl, jh, lg: GBuffer,
                     hg: GBuffer, out_b: torch.Tensor) -> bool:
    """Batch element ``i`` by the compiled kernel into ``out_b`` ``(C, H, W)``; False (``out_b``
    incomplete) when ``low_b`` ``(C, h, w)`` holds a value that is not finite. Only views and
    no-op conversions of the G-buffer layers here (see :func:`tctorch.core.kernels.joint_bilateral`)."""
    dt = low_b.dtype
    h, w = low_b.shape[-2:]
    ay = _axis(factor * h, factor, s.taps, float(jl[1]), float(jh[1]))
    ax = _axis(factor * w, factor, s.taps, float(jl[0]), float(jh[0]))

    def layers(g):
        def one(t, on=True):
            return kernels.kernel_layer(t[i], dt) if on else None
        return (one(g.hit)[0], one(g.depth, s.depth)[0] if s.depth else None, one(g.normal, s.normal),
                one(g.object_id, s.object_id)[0] if s.object_id else None)

    return kernels.joint_bilateral(
        low_b.contiguous(), *layers(lg), *layers(hg),
        torch.tensor(ay.dist, dtype=torch.float64), torch.tensor(ax.dist, dtype=torch.float64),
        (factor, s.taps, ay.pad, ay.start, ax.pad, ax.start), s.sigma_spatial, 1.0 / s.sigma_normal,
        -0.5 / s.sigma_depth ** 2, _exp_floor(dt), LOG_WEIGHT_RANGE, out_b)


class _Plan:
    """One batch element's geometry and guides in the phase-plane layout, ready for the band loop."""

    def __init__(self, b, factor, s, jl, jh, lg, hg, dtype, device, shape):
        k = s.taps
        self.k, self.f = k, factor
        self.ay, self.ax, self.log_spatial = _geometry(factor, s, jl, jh, shape, dtype, device)
        zl, nl, cl = lg
        ay, ax = self.ay, self.ax
        self.cl = _pad_low(cl[b], ay, ax, k, float(OUTSIDE_CLASS))
        self.zl = None if zl is None else _pad_low(zl[b], ay, ax, k, 0.0)
        self.nl = None if nl is None else _pad_low(nl[b], ay, ax, k, 0.0)
        self.zh, self.nh, self.ch = _high_planes(hg, b, s, ay, ax, dtype, device)
        self.band = min(ay.blocks, max(1, BAND_ELEMENTS // (k * k * factor * factor * ax.blocks)))
        self.floor = _exp_floor(dtype)
        self.work = torch.empty(3, k * k, factor, factor, self.band, ax.blocks, dtype=dtype, device=device)

    def with_band(self, rows: int) -> None:
        """Make the work buffers hold ``rows`` block rows at once."""
        if rows > self.band:
            self.band = rows
            self.work = self.work.new_empty(3, *self.work.shape[1:4], rows, self.work.shape[-1])

    def weights(self, rows: slice, s: JointBilateralSettings) -> torch.Tensor:
        """``(K, f, f, r, Bx)`` weights of block rows ``rows`` (not normalised; 0 at another class).

        The log weight is the spatial term, ``-((z_q - z_p) / z_p)^2 / (2 sigma_depth^2)`` and ``n_p .
        n_q / sigma_normal`` (that is ``-(1 - n_p . n_q) / sigma_normal`` up to a per-pixel constant,
        which the normalisation removes).
        """
        k, bx = self.k, self.ax.blocks
        n = rows.stop - rows.start
        logw, tmp, match = self.work[:, ..., :n, :]
        if self.nl is not None:
            nq = _taps(self.nl, k, rows, bx)  # (K, 3, 1, 1, r, Bx)
            nh = self.nh[..., rows, :]
            a = 1.0 / s.sigma_normal
            torch.addcmul(self.log_spatial, nq[:, 0], nh[0], value=a, out=logw)
            logw.addcmul_(nq[:, 1], nh[1], value=a).addcmul_(nq[:, 2], nh[2], value=a)
        else:
            logw.copy_(self.log_spatial.expand_as(logw))
        if self.zl is not None:
            r = torch.mul(_taps(self.zl, k, rows, bx), self.zh[..., rows, :], out=tmp)  # z_q / z_p
            r.sub_(1.0)
            logw.addcmul_(r, r, value=-0.5 / s.sigma_depth ** 2)
        # classes are integers held in floats: 1 - d^2 is 1 at equal classes and <= 0 elsewhere
        torch.sub(_taps(self.cl, k, rows, bx), self.ch[..., rows, :], out=match)
        match.square_().neg_().add_(1.0).clamp_min_(0.0)
        # subtract each pixel's largest log weight among its class's samples, so that exp neither
        # underflows however far the guides differ nor leaves its fast range; the other classes'
        # taps are pushed below every sample of the class by adding (match - 1) * 4 R, which is
        # exactly 0 at the class's taps (the shift is exact: the best tap weighs exactly 1)
        logw.clamp_min_(-LOG_WEIGHT_RANGE)
        top = torch.add(logw, torch.sub(match, 1.0, out=tmp), alpha=4.0 * LOG_WEIGHT_RANGE, out=tmp).amax(0)
        logw.sub_(top).clamp_(self.floor, 0.0)
        return torch.exp(logw, out=logw).mul_(match)

    def spatial(self, rows: slice) -> torch.Tensor:
        """``(K, f, f, r, Bx)``-broadcastable spatial weights alone (the fallback), 0 outside the image."""
        inside = (_taps(self.cl, self.k, rows, self.ax.blocks) != OUTSIDE_CLASS).to(self.log_spatial.dtype)
        return self.log_spatial.exp() * inside


def _band_values(plan: _Plan, rows: slice, s, low_b: torch.Tensor, finite: bool,
                 out: torch.Tensor | None) -> torch.Tensor:
    """``(C, f, f, r, Bx)`` filtered values of one band of block rows (phase-plane layout), written
    into ``out`` if given (the autograd path allocates)."""
    k, bx = plan.k, plan.ax.blocks
    with torch.no_grad():
        w = plan.weights(rows, s)
        den = w.sum(0)  # >= 1 (the best tap of the pixel's class weighs 1), or 0 without one
        if not bool(den.amin() > 0):  # some pixel has no sample of its class: the spatial weights alone
            w.addcmul_(plan.spatial(rows), (1.0 - den).clamp_min_(0.0))
            den = w.sum(0)
    v = _taps(low_b, k, rows, bx)  # (K, C, 1, 1, r, Bx)
    if finite:
        if out is None:
            return sum(w[t] * v[t] for t in range(k * k)) / den
        torch.mul(w[0], v[0], out=out)
        for t in range(1, k * k):
            out.addcmul_(w[t], v[t])
        return out.div_(den)
    ok = torch.isfinite(v)
    v0 = torch.where(ok, v, torch.zeros((), dtype=v.dtype))
    wc = w[:, None] * ok  # (K, C, f, f, r, Bx): per channel, only the finite samples
    den_c = wc.sum(0)
    empty = den_c == 0
    if any_true(empty):
        with torch.no_grad():
            wc = torch.where(empty, plan.spatial(rows)[:, None] * ok, wc)
        den_c = wc.sum(0)
    res = (wc * v0).sum(0) / den_c.clamp_min(torch.finfo(w.dtype).tiny)
    return res if out is None else out.copy_(res)


def _prepare(low, low_guides, high_guides, factor, low_jitter, high_jitter, settings, overrides):
    s = resolve_settings(JointBilateralSettings, settings, overrides)
    d = _check_inputs(low, low_guides, high_guides, factor)
    b, h, w = d["B"], d["h"], d["w"]
    jl = _jitter(low_jitter, b, "low_jitter", (h, w))
    jh = _jitter(high_jitter, b, "high_jitter", (factor * h, factor * w))
    for layer in ("depth", "normal", "object_id"):
        if getattr(s, layer):
            _required(low_guides, layer, "low_guides")
            _required(high_guides, layer, "high_guides")
    return s, d, jl, jh


def joint_bilateral_upsample(low: torch.Tensor, low_guides: GBuffer, high_guides: GBuffer, factor: int,
                             low_jitter=None, high_jitter=None, settings: JointBilateralSettings | None = None,
                             **overrides) -> torch.Tensor:
    """Joint bilateral upsampling of ``low`` guided by the full-resolution G-buffer (module notes).

    Args:
        low: ``(B, C, h, w)`` float32/float64, any units: the low-resolution samples. A NaN/Inf
            sample is left out of every other pixel's sum (per channel); the full-resolution pixels
            whose *nearest* sample it is keep it (the bad value stays where it was, nowhere else).
        low_guides: the low-resolution :class:`GBuffer` ``(B, ·, h, w)``: ``hit`` and, for the
            terms that are on, ``depth`` (view z, world units), ``normal`` (unit, any one space
            shared with ``high_guides``) and ``object_id``.
        high_guides: the full-resolution :class:`GBuffer` ``(B, ·, factor h, factor w)``, same layers.
        factor: int >= 1, the size ratio. ``1`` returns ``low`` itself (the samples are the pixels).
        low_jitter: the low-resolution camera's sub-pixel offset, ``(B, 2)``/``(2,)`` (x, y)
            low-resolution pixels, or that :class:`Camera` (its jitter); None: 0. Sample ``(i, j)``
            sits at full-resolution ``x = factor (j + 0.5 + jx)``.
        high_jitter: the same for the full-resolution camera (pixel ``(I, J)`` sits at ``x = J +
            0.5 + jx``); None: 0.
        settings / overrides: :class:`JointBilateralSettings` or its fields.
    Returns:
        ``(B, C, factor h, factor w)``, dtype of ``low``: at every pixel a weighted mean of its
        ``taps x taps`` nearest samples with weights summing to 1. Samples of another object id or
        of background at a hit (and hit at background) weigh 0; where no sample has the pixel's id
        (a feature thinner than the low-resolution grid), the spatial weights alone are used.
        Differentiable with respect to ``low`` (not the guides). Empty images give empty results.

    >>> gb = lambda h, w: GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), depth=torch.ones(1, 1, h, w),
    ...                           normal=torch.ones(1, 3, h, w) / 3 ** 0.5,
    ...                           object_id=torch.zeros(1, 1, h, w, dtype=torch.int32))
    >>> joint_bilateral_upsample(torch.rand(1, 3, 4, 6), gb(4, 6), gb(8, 12), 2).shape
    torch.Size([1, 3, 8, 12])
    """
    s, d, jl, jh = _prepare(low, low_guides, high_guides, factor, low_jitter, high_jitter, settings, overrides)
    if factor == 1:
        return low
    b, c, h, w = d["B"], d["C"], d["h"], d["w"]
    if b == 0 or c == 0 or h == 0 or w == 0:
        return low.new_zeros(b, c, factor * h, factor * w)
    grad = low.requires_grad and torch.is_grad_enabled()
    out = None if grad else low.new_empty(b, c, factor * h, factor * w)
    # the compiled kernel first, with no torch operation before it (see
    # tctorch.core.kernels.joint_bilateral); it declines non-finite samples
    if out is not None and _native_ok(low, s) and all(
            _native_upsample(low[i], i, factor, s, jl[i], jh[i], low_guides, high_guides, out[i]) for i in range(b)):
        return out
    finite = bool(torch.isfinite(low).all())
    lg = _guides(low_guides, s, "low_guides", low.dtype)
    outs = []
    for i in range(b):
        plan = _Plan(i, factor, s, jl[i], jh[i], lg, high_guides, low.dtype, low.device, (h, w))
        low_b = _pad_low(low[i], plan.ay, plan.ax, s.taps, 0.0)
        ay, ax = plan.ay, plan.ax
        starts = range(0, ay.blocks, plan.band)
        if grad:
            bands = [_band_values(plan, slice(r, min(r + plan.band, ay.blocks)), s, low_b, finite, None)
                     for r in starts]
            full = _from_blocks(torch.cat(bands, -2), ay, ax, factor * h, factor * w)
        else:
            planes = low.new_empty(c, factor, factor, ay.blocks, ax.blocks)
            for r in starts:
                rows = slice(r, min(r + plan.band, ay.blocks))
                _band_values(plan, rows, s, low_b, finite, planes[..., rows, :])
            _from_planes(out[i], planes, _phase_ranges(ay, factor * h), _phase_ranges(ax, factor * w))
            full = out[i]
        if not finite:
            near = _nearest(low[i], plan)
            full = torch.where(torch.isfinite(near), full, near)
            if out is not None:
                out[i].copy_(full)
        outs.append(full)
    return torch.stack(outs) if out is None else out


def _nearest_index(ax: _Axis, n_high: int, f: int) -> torch.Tensor:
    """``(n_high,)`` int64: the low-resolution index of each full-resolution pixel's nearest sample."""
    idx = torch.arange(n_high) + ax.pad
    near = torch.tensor(ax.nearest)[idx % f]
    return idx // f + ax.start + near


def _nearest(low_b: torch.Tensor, plan: _Plan) -> torch.Tensor:
    """``(C, H, W)``: each full-resolution pixel's nearest sample (clamped to the image)."""
    c, h, w = low_b.shape
    iy = _nearest_index(plan.ay, plan.f * h, plan.f).clamp(0, h - 1).to(low_b.device)
    ix = _nearest_index(plan.ax, plan.f * w, plan.f).clamp(0, w - 1).to(low_b.device)
    return low_b.index_select(1, iy).index_select(2, ix)


def _resample_inputs(low, factor, low_jitter, high_jitter):
    """Checked ``(B, C, h, w, low jitter, high jitter)`` of a guide-free resampler; jitters None if empty."""
    check_float(low, "low")
    check_int(factor, "factor", 1)
    d = check_shape(low, ["B", "C", "h", "w"], "low")
    b, c, h, w = d["B"], d["C"], d["h"], d["w"]
    if b == 0 or c == 0 or h == 0 or w == 0:
        return b, c, h, w, None, None
    return (b, c, h, w, _jitter(low_jitter, b, "low_jitter", (h, w)),
            _jitter(high_jitter, b, "high_jitter", (factor * h, factor * w)))


def nearest_upsample(low: torch.Tensor, factor: int, low_jitter=None, high_jitter=None) -> torch.Tensor:
    """``(B, C, factor h, factor w)``: every full-resolution pixel takes its nearest sample's value.

    ``low`` ``(B, C, h, w)`` float, any units; jitters as in :func:`joint_bilateral_upsample`
    (nearest by the samples' real positions). Differentiable with respect to ``low``.
    """
    b, c, h, w, jl, jh = _resample_inputs(low, factor, low_jitter, high_jitter)
    if jl is None:
        return low.new_zeros(b, c, factor * h, factor * w)
    outs = []
    for i in range(b):
        ay = _axis(factor * h, factor, 1, float(jl[i, 1]), float(jh[i, 1]))
        ax = _axis(factor * w, factor, 1, float(jl[i, 0]), float(jh[i, 0]))
        iy = _nearest_index(ay, factor * h, factor).clamp(0, h - 1).to(low.device)
        ix = _nearest_index(ax, factor * w, factor).clamp(0, w - 1).to(low.device)
        outs.append(low[i].index_select(1, iy).index_select(2, ix))
    return torch.stack(outs)


def resize_upsample(low: torch.Tensor, factor: int, low_jitter=None, high_jitter=None,
                    mode: str = "bilinear") -> torch.Tensor:
    """Plain resize of ``low`` by ``factor`` (``grid_sample``), each sample at its real position.

    The guide-free baseline of :func:`joint_bilateral_upsample`: ``low`` ``(B, C, h, w)`` float,
    any units; jitters as there (a shifted phase moves the interpolation grid with it); ``mode``
    ``"bilinear"``, ``"bicubic"`` or ``"nearest"``; the border is extended. Returns ``(B, C,
    factor h, factor w)``, differentiable with respect to ``low``.
    """
    if mode not in ("bilinear", "bicubic", "nearest"):
        raise SettingsError(f"mode: expected 'bilinear', 'bicubic' or 'nearest', got {mode!r}")
    b, c, h, w, jl, jh = _resample_inputs(low, factor, low_jitter, high_jitter)
    if jl is None:
        return low.new_zeros(b, c, factor * h, factor * w)
    ys = torch.arange(factor * h, dtype=torch.float64) + 0.5
    xs = torch.arange(factor * w, dtype=torch.float64) + 0.5
    # full-resolution pixel centre (x + jx_high) / factor, in low-resolution pixels whose sample j
    # sits at j + 0.5 + jx_low: grid_sample's coordinate is that minus the low jitter
    gx = (xs[None] + jh[:, :1]) / factor - jl[:, :1]  # (B, W)
    gy = (ys[None] + jh[:, 1:]) / factor - jl[:, 1:]  # (B, H)
    grid = torch.stack((gx[:, None, :].expand(b, factor * h, -1), gy[:, :, None].expand(b, -1, factor * w)), -1)
    grid = pixel_to_ndc(grid, h, w).to(device=low.device, dtype=low.dtype)
    return torch.nn.functional.grid_sample(low, grid, mode=mode, padding_mode="border", align_corners=False)


def joint_bilateral_weights(low_guides: GBuffer, high_guides: GBuffer, factor: int, low_jitter=None,
                            high_jitter=None, settings: JointBilateralSettings | None = None,
                            dtype: torch.dtype = torch.float32, **overrides) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised weights :func:`joint_bilateral_upsample` uses, for inspection and tests.

    Returns ``(weights, index)``, each ``(B, K, factor h, factor w)`` with ``K = taps ** 2``:
    ``weights`` in ``dtype`` sum to 1 over ``K`` at every pixel; ``index`` int64 is the flat
    low-resolution index ``i * w + j`` of each tap, ``-1`` for taps outside the image (weight 0).
    Memory grows with ``K`` times the full-resolution size: meant for small images.
    """
    b, h, w = low_guides.shape
    probe = torch.zeros(b, 1, h, w, dtype=dtype, device=low_guides.hit.device)
    s, d, jl, jh = _prepare(probe, low_guides, high_guides, factor, low_jitter, high_jitter, settings, overrides)
    lg = _guides(low_guides, s, "low_guides", dtype)
    k = s.taps
    ws, ids = [], []
    for i in range(b):
        plan = _Plan(i, factor, s, jl[i], jh[i], lg, high_guides, dtype, probe.device, (h, w))
        plan.with_band(plan.ay.blocks)
        rows = slice(0, plan.ay.blocks)
        with torch.no_grad():
            wt = plan.weights(rows, s)
            wt = torch.where(wt.sum(0) == 0, plan.spatial(rows), wt)
            wt = wt / wt.sum(0)
        ay, ax = plan.ay, plan.ax
        gy = torch.arange(ay.blocks)[:, None] + ay.start + torch.arange(k)[None]  # (By, k)
        gx = torch.arange(ax.blocks)[:, None] + ax.start + torch.arange(k)[None]
        iy = gy.T[:, None, None, None, :, None].expand(k, k, factor, factor, ay.blocks, ax.blocks)
        ix = gx.T[None, :, None, None, None, :].expand(k, k, factor, factor, ay.blocks, ax.blocks)
        flat = torch.where((iy >= 0) & (iy < h) & (ix >= 0) & (ix < w), iy * w + ix, -1)
        ws.append(_from_blocks(wt, ay, ax, factor * h, factor * w))
        ids.append(_from_blocks(flat.reshape(k * k, factor, factor, ay.blocks, ax.blocks), ay, ax, factor * h,
                                factor * w).to(probe.device))
    return torch.stack(ws), torch.stack(ids)


class JointBilateralUpsample(nn.Module):
    """``nn.Module`` of :func:`joint_bilateral_upsample`; holds the factor and the settings only."""

    def __init__(self, factor: int, settings: JointBilateralSettings | None = None, **overrides):
        super().__init__()
        self.factor = check_int(factor, "factor", 1)
        self.settings = resolve_settings(JointBilateralSettings, settings, overrides)

    def forward(self, low: torch.Tensor, low_guides: GBuffer, high_guides: GBuffer, low_jitter=None,
                high_jitter=None) -> torch.Tensor:
        return joint_bilateral_upsample(low, low_guides, high_guides, self.factor, low_jitter, high_jitter,
                                        self.settings)

    def extra_repr(self) -> str:
        return f"factor={self.factor}, {self.settings!r}"


def _leave_one_out(low: torch.Tensor, low_guides: GBuffer, s: JointBilateralSettings) -> torch.Tensor:
    """``(B, 1, h, w)``: each sample's squared difference (mean over channels) from the bilateral mean of
    its 8 neighbours, the sample itself left out — the spatial estimate's error, measured where the
    truth is known.

    Weights as :func:`joint_bilateral_upsample`'s between low-resolution samples (Gaussian of the
    distance in low-resolution pixels, of the relative depth difference, the normal term, class
    equality); where no neighbour shares the sample's class, the spatial weights alone. Samples
    that are not finite are left out (their own entry is 0).
    """
    z, n, cls = _guides(low_guides, s, "low_guides", low.dtype)
    ok = torch.isfinite(low).all(1)  # (B, h, w)
    v = torch.where(ok[:, None], low, torch.zeros((), dtype=low.dtype))

    def pad(x, value):
        return torch.nn.functional.pad(x, (1, 1, 1, 1), value=value)

    h, w = low.shape[-2:]
    vp, okp, clp = pad(v, 0.0), pad(ok.to(low.dtype), 0.0), pad(cls, float(OUTSIDE_CLASS))
    zp = None if z is None else pad(z, 0.0)
    np_ = None if n is None else pad(n, 0.0)
    inv_z = None if z is None else torch.where(z > 0, 1.0 / z.clamp_min(torch.finfo(low.dtype).tiny), 0.0)
    num, den, num_s, den_s = 0.0, 0.0, 0.0, 0.0
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            sl = (..., slice(1 + dy, 1 + dy + h), slice(1 + dx, 1 + dx + w))
            logw = torch.full_like(cls, -(dy * dy + dx * dx) / (2 * s.sigma_spatial ** 2))
            if np_ is not None:
                logw = logw - (1.0 - (np_[sl] * n).sum(1)) / s.sigma_normal
            if zp is not None:
                logw = logw - (zp[sl] * inv_z - 1.0).square() / (2 * s.sigma_depth ** 2)
            inside = (clp[sl] != OUTSIDE_CLASS).to(low.dtype) * okp[sl]
            wq = torch.exp(logw.clamp_min(_exp_floor(low.dtype))) * (clp[sl] == cls).to(low.dtype) * okp[sl]
            ws = math.exp(-(dy * dy + dx * dx) / (2 * s.sigma_spatial ** 2)) * inside
            num, den = num + wq[:, None] * vp[sl], den + wq
            num_s, den_s = num_s + ws[:, None] * vp[sl], den_s + ws
    tiny = torch.finfo(low.dtype).tiny
    pred = torch.where((den > 0)[:, None], num / den.clamp_min(tiny)[:, None], num_s / den_s.clamp_min(tiny)[:, None])
    return pred, (ok & (den_s > 0))[:, None]


# ------------------------------------------------------------------------- the temporal part
@dataclass(frozen=True)
class SpatioTemporalSettings:
    """Settings of :class:`SpatioTemporalUpsampler` (the module notes give the rules they enter)."""

    factor: int = 4  # full-resolution pixels per low-resolution pixel, per axis
    spatial: JointBilateralSettings = field(default_factory=JointBilateralSettings)  # the spatial estimate
    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # the cache's miss tests
    spatial_filter: bool = True  # False: temporal only (the nearest new sample where the cache has nothing)
    gradient_scale: float = 0.5  # relative change at which the spatial estimate takes a pixel over
    gradient_decay: float = 0.5  # per-frame decay of the smoothed gradient (0: no memory)
    alpha: float = 1.0  # weight of a new sample at its own pixel (1: replaces; < 1 averages noisy samples)
    coverage: float = 0.25  # cache confidence (share of sampled pixels in its fetch) that is trusted fully
    spatial_error_scale: float = 1.0  # spatial estimate's squared error per squared leave-one-out residual
    error_power: float = 2.0  # sharpness of the error-ratio weight (1: inverse-variance weighting)
    error_window: int = 5  # odd, samples: the measured squared errors are averaged over this window

    def __post_init__(self):
        check_int(self.factor, "factor", 1, 16)
        if not isinstance(self.spatial, JointBilateralSettings):
            raise SettingsError(f"spatial: expected JointBilateralSettings, got {type(self.spatial).__name__}")
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")
        check_bool(self.spatial_filter, "spatial_filter")
        check_range(self.gradient_scale, "gradient_scale", 0.0, lo_open=True)
        check_range(self.gradient_decay, "gradient_decay", 0.0, 1.0, hi_open=True)
        check_range(self.alpha, "alpha", 0.0, 1.0, lo_open=True)
        check_range(self.coverage, "coverage", 0.0, 1.0, lo_open=True)
        check_range(self.spatial_error_scale, "spatial_error_scale", 0.0, lo_open=True)
        check_range(self.error_power, "error_power", 0.0, lo_open=True)
        check_int(self.error_window, "error_window", 1, 15)
        if self.error_window % 2 == 0:
            raise SettingsError(f"error_window: expected an odd window, got {self.error_window}")


def _phases_of(low_jitter: torch.Tensor, high_jitter: torch.Tensor, f: int) -> list[tuple[int, int]]:
    """Per batch element the ``(row, column)`` full-resolution offset the samples sit on (else an error)."""
    out = []
    for jl, jh in zip(low_jitter.tolist(), high_jitter.tolist()):
        pos = [f * (0.5 + jl[1]) - 0.5 - jh[1], f * (0.5 + jl[0]) - 0.5 - jh[0]]  # offset within the block
        r = [round(p) for p in pos]
        if any(abs(p - q) > PHASE_TOLERANCE for p, q in zip(pos, r)) or not all(0 <= q < f for q in r):
            raise SettingsError(f"low_jitter {jl} does not put the samples on full-resolution pixel centres "
                                f"(offsets {pos} in the {f}x{f} block): render the low resolution with "
                                f"low_camera(camera, {f}, sample_phase(k, {f}))")
        out.append((r[0], r[1]))
    return out


def _background_kept(frame: Frame, previous: Frame, taps: ReprojectionTaps) -> torch.Tensor | None:
    """``(B, 1, H, W)`` bool: the background pixels whose history is their own pixel's (None: none).

    The reprojection's tests miss at every background pixel (it has no surface to compare), yet
    where the view is still a background pixel that was background before looks along the same
    ray, so its cached samples are its own: without them, a background pixel in a gap thinner than
    the low-resolution grid, whose window holds no background sample, would take the spatial
    fallback's foreground mix at every frame but the one sampling it. The view is still in a batch
    element whose cameras are both given and equal (intrinsics, pose and jitter; objects may move)
    or, without cameras, whose motion is still everywhere (the frame's static test); a change of
    the background's shading is the temporal gradient's to catch, as at hits.
    """
    cam, prev_cam = frame.camera, previous.camera
    b = frame.shape[0]
    if taps.identity:
        still = None
    elif cam is not None and prev_cam is not None:  # the view alone: a still motion field with the cameras
        still = identity_elements(torch.zeros(b, 2, 1, 1, device=frame.gbuffer.hit.device), cam, prev_cam)
    else:
        still = identity_elements(frame.gbuffer.motion, None, None)
    if still is not None and not any_true(still):
        return None
    keep = ~frame.gbuffer.hit & ~previous.gbuffer.hit
    return keep if still is None else keep & still.view(b, 1, 1, 1)


class SpatioTemporalUpsampler(TemporalTechnique):
    """``update(frame, low, low_guides, low_jitter)`` -> ``(B, C, H, W)`` full-resolution estimate.

    Args of :meth:`update`:
        frame: the full-resolution :class:`Frame` (``hit``, the guide layers of
            ``settings.spatial``, ``motion`` and the layers of ``settings.reproject``'s tests; its
            camera's jitter, if a camera is given, places the pixels).
        low: ``(B, C, H / factor, W / factor)`` float32/float64, any units: this frame's
            low-resolution shading.
        low_guides: its :class:`GBuffer` (``hit`` and the guide layers).
        low_jitter: the low-resolution camera (or its ``(B, 2)`` jitter, low-resolution pixels): it
            must put the samples on full-resolution pixel centres, e.g. ``low_camera(camera,
            factor, sample_phase(frame.index, factor))``.

    Returns the blend ``lerp(spatial, cache, confidence)`` (module notes), dtype of ``low``. A NaN or
    Inf in ``low`` raises :class:`~tctorch.core.errors.NonFiniteError` before any state changes (the
    rule of every temporal technique, :func:`~tctorch.core.checks.check_finite_sample`; the stateless
    :func:`joint_bilateral_upsample` leaves such a sample out instead). :attr:`confidence` ``(B, 1, H, W)``
    and :attr:`gradient` (the smoothed ``lambda``) are kept for inspection. Buffers are allocated
    at the first update; a cut, a skipped frame or a new size starts afresh.
    """

    settings_class = SpatioTemporalSettings

    def __init__(self, settings: SpatioTemporalSettings | None = None, **overrides):
        super().__init__(settings, **overrides)
        self._reset_history()

    def _reset_history(self) -> None:
        self._state: torch.Tensor | None = None  # (B, C + 2, H, W): cache x confidence, confidence, gradient

    def _check_inputs(self, frame: Frame, low: torch.Tensor, low_guides: GBuffer, low_jitter=None) -> None:
        check_float(low, "low", allow_half=False)
        check_finite_sample(low, "SpatioTemporalUpsampler")

    @property
    def confidence(self) -> torch.Tensor | None:
        return None if self._state is None else self._state[:, -2:-1]

    @property
    def gradient(self) -> torch.Tensor | None:
        return None if self._state is None else self._state[:, -1:]

    def _errors(self, low: torch.Tensor, low_guides: GBuffer, h_at: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
        """``(B, 3, h, w)``: the spatial and the cache estimate's measured squared errors at the new
        samples, window-averaged (module notes), each times the third channel, 1 where any sample
        of the window had both (else all 0): the normalised convolution's inputs."""
        s = self.settings
        dt = low.dtype
        zero = torch.zeros((), dtype=dt)
        # the spatial estimate at each sample from its neighbours (the sample itself left out)
        pred, has_pred = _leave_one_out(low, low_guides, s.spatial)
        use = (known & has_pred).to(dt)
        err_s = torch.where(use > 0, pred - low, zero).square().mean(1, keepdim=True) * s.spatial_error_scale
        # the cache where the new samples meet it: its oldest part (sampled factor^2 frames ago)
        err_c = torch.where(use > 0, h_at - low, zero).square().mean(1, keepdim=True)
        if s.error_window > 1:
            def pool(x):
                return torch.nn.functional.avg_pool2d(x, s.error_window, 1, s.error_window // 2,
                                                      count_include_pad=False)

            err_s, err_c, cover = pool(err_s), pool(err_c), pool(use)
        else:
            cover = use
        tiny = torch.finfo(dt).tiny
        has = (cover > 0).to(dt)
        return torch.cat((torch.where(cover > 0, err_s / cover.clamp_min(tiny), zero) * has,
                          torch.where(cover > 0, err_c / cover.clamp_min(tiny), zero) * has, has), 1)

    def _step(self, frame: Frame, previous: Frame | None, low: torch.Tensor, low_guides: GBuffer,
              low_jitter=None) -> torch.Tensor:
        s = self.settings
        f = s.factor
        check_float(low, "low", allow_half=False)
        b, hh, wh = frame.shape
        if hh % f or wh % f:
            raise ShapeError(f"frame: factor {f} must divide the full-resolution size {wh}x{hh}")
        d = check_shape(low, [b, "C", hh // f, wh // f], "low")
        c = d["C"]
        jl = _jitter(low_jitter, b, "low_jitter", (hh // f, wh // f))
        jh = _jitter(frame.camera, b, "frame.camera", (hh, wh))
        phases = _phases_of(jl, jh, f)
        dt = low.dtype
        state = self._state
        if previous is None or state is None or state.shape != (b, c + 2, hh, wh) or state.dtype != dt:
            hist = torch.zeros(b, c + 2, hh, wh, dtype=dt, device=low.device)
        else:
            taps = frame.taps(s.reproject)  # shared with every technique of this frame
            keep = _background_kept(frame, previous, taps)
            if keep is None:
                hist = fetch(state, taps)  # 0 at misses: no confidence, no gradient
            elif taps.identity:  # one masked read (none at all where nothing misses)
                hist = fetch(state, replace(taps, valid=taps.valid | keep))
            else:
                hist = torch.where(keep, state, fetch(state, taps))
        # the cache travels premultiplied by its confidence, so that a bilinear fetch between a
        # sampled pixel and one without history returns the sampled value (with part confidence)
        c_r, g_r = hist[:, c:c + 1], hist[:, c + 1:]
        h_r = torch.where(c_r > 0, hist[:, :c] / c_r.clamp_min(torch.finfo(dt).tiny), torch.zeros((), dtype=dt))
        # the cache at the new samples' pixels
        h_at = torch.stack([h_r[i, :, a::f, o::f] for i, (a, o) in enumerate(phases)])
        c_at = torch.stack([c_r[i, :, a::f, o::f] for i, (a, o) in enumerate(phases)])
        ok = torch.isfinite(low).all(1, keepdim=True)
        known = (c_at > 0) & ok
        zero = torch.zeros((), dtype=dt)
        grad = (low - h_at).abs() / torch.maximum(low.abs(), h_at.abs()).clamp_min(GRADIENT_FLOOR)
        lam = (grad.amax(1, keepdim=True) / s.gradient_scale).clamp(max=1.0)
        lam = torch.where(known, lam, zero)
        kn = known.to(dt)
        tiny = torch.finfo(dt).tiny
        if s.spatial_filter:
            spread_in = torch.cat((lam * kn, kn, self._errors(low, low_guides, h_at, known)), 1)
            both = joint_bilateral_upsample(torch.cat((low, spread_in), 1), low_guides, frame.gbuffer, f, jl, jh,
                                            s.spatial)
        else:
            both = nearest_upsample(torch.cat((low, lam * kn, kn), 1), f, jl, jh)
        spatial, num, den = both[:, :c], both[:, c:c + 1], both[:, c + 1:c + 2]
        lam_full = torch.where(den > 0, num / den.clamp_min(tiny), zero)
        if s.spatial_filter:  # the cache's weight from the two measured errors (module notes)
            fden = both[:, c + 4:]
            var_s = torch.where(fden > 0, both[:, c + 2:c + 3] / fden.clamp_min(tiny), zero)
            var_c = torch.where(fden > 0, both[:, c + 3:c + 4] / fden.clamp_min(tiny), zero)
            fit = 1.0 / (1.0 + (var_c / var_s.clamp_min(VARIANCE_FLOOR)).pow(s.error_power))
        else:  # temporal only: the nearest sample is a fallback, not an estimate to weigh
            fit = torch.ones_like(c_r)
        g = torch.maximum(lam_full, s.gradient_decay * g_r)
        conf = torch.minimum(c_r, 1.0 - g)  # capped by the change since the last sample, not compounded
        cache = h_r.clone()
        for i, (a, o) in enumerate(phases):
            okb = ok[i]
            refresh = torch.maximum(g[i, :, a::f, o::f], torch.full_like(okb, s.alpha, dtype=dt))
            a_new = torch.where(c_at[i] > 0, refresh, torch.ones((), dtype=dt))
            blended = torch.lerp(h_at[i], torch.where(okb, low[i], h_at[i]), a_new)
            cache[i, :, a::f, o::f] = blended
            conf[i, :, a::f, o::f] = torch.where(okb, torch.ones((), dtype=dt), conf[i, :, a::f, o::f])
            fit[i, :, a::f, o::f] = torch.where(okb, torch.ones((), dtype=dt), fit[i, :, a::f, o::f])
        # the blend trusts a cache that is partly covered: its value comes from samples at most a
        # pixel away; where it is covered, the measured errors decide (module notes)
        weight = (conf / s.coverage).clamp_(max=1.0) if s.coverage < 1.0 else conf
        weight = weight * fit
        out = torch.lerp(spatial, cache, weight)
        self._state = torch.cat((cache * conf, conf, g), 1).detach()
        return out
