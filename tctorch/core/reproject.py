"""Reverse reprojection: previous-frame coordinates, history fetch and cache validity.

API summary (all tensors ``(B, C, H, W)``, dtype/device follow the inputs):

* ``ReprojectSettings`` — dataclass: filter (``"nearest"`` / ``"bilinear"``), the five switchable
  cache-miss tests (``outside``, ``depth``, ``normal``, ``object_id``, ``background``) and their
  tolerances. Build with ``ReprojectSettings(...)`` or ``settings_from(ReprojectSettings, d)``.
* ``previous_coordinates(motion) -> (B, 2, H, W)`` — pi_{t-1}(p) = pixel centre + backward motion.
* ``reprojection_taps(current, previous, settings=None, camera=None, prev_camera=None)
  -> ReprojectionTaps`` — where to read the history and with which (validated, renormalised)
  weights; ``.valid`` is the hit mask. Compute once per frame, fetch many buffers with it.
* ``fetch(history, taps, out=None) -> (B, C, H, W)`` — the history read through the taps;
  0 at misses (never NaN, whatever the history holds there). Differentiable w.r.t. ``history``.
* ``reproject(history, current, previous, settings=None, camera=None, prev_camera=None,
  out=None) -> Reprojection(values, valid, taps)`` — the two steps in one call.
* ``motion_from_depth(depth, camera, prev_camera) -> (motion, prev_depth)`` — backward motion and
  previous-view depth of a static scene seen by two cameras (float64 relative transform).
* ``Reprojector(nn.Module)`` — holds a ``ReprojectSettings``; ``forward == reproject``.
* ``is_static(motion, camera=None, prev_camera=None) -> bool`` — the static-frame test (below).
* ``identity_pair(motion, camera=None, prev_camera=None) -> bool`` — static and sampled alike (the
  cameras' jitters equal): the pair whose taps are the identity; ``identity_elements`` the same test
  per batch element, ``(B,)`` bool.
* ``taps_kind(motion, camera=None, prev_camera=None) -> str`` — which taps a pair takes: ``"identity"``,
  ``"still"`` (static, the jitter changed: the pixel itself with the slope allowance) or ``"general"``.
* ``still_taps(valid, settings) -> ReprojectionTaps`` — the still pair's taps from its hit mask.
* ``geometry_dtype(dtype)`` — the dtype pixel coordinates and depths are computed in.
* ``tap_sets_computed()`` / ``count_tap_sets(n)`` / ``check_taps_inputs(current, previous, settings)`` —
  the count of reprojections made (a technique computing its taps in its own pass counts them too) and
  the checks of a frame pair's layers.
* ``native_available() -> bool`` / ``set_native(enabled) -> bool`` — the optional compiled CPU
  kernels (one pass for the taps, one for the fetch, one fused frame step for
  :class:`tctorch.core.cache.ReprojectionCache`; same results as the torch code, used for
  float32/float64 CPU tensors without gradients; see :mod:`tctorch.core.kernels`). The torch
  code is the reference.

What "current" and "previous" are: :class:`tctorch.GBuffer` s of this frame and of the frame
whose shading the history holds. Layers read (``None`` disables nothing silently: a test whose
layers are missing raises :class:`SettingsError` — switch it off instead):

=============  ==================================  ======================================
test           current frame                       previous frame
=============  ==================================  ======================================
(always)       ``motion``                          —
outside        —                                   —
depth          ``prev_depth``                      ``depth``
normal         ``normal``                          ``normal``
object_id      ``object_id``                       ``object_id``
background     ``hit``                             ``hit`` (or ``depth`` finite)
=============  ==================================  ======================================

How a pixel is tested (bilinear; nearest is the same with its one tap): the four taps around
pi_{t-1}(p) are validated one by one (in the image; cached depth within
``depth_tolerance * z + depth_slope * slope``, the slope being the larger one-sided per-pixel depth
change of the two surfaces compared; normal within ``acos(normal_cos)``; same object id; not
background), the valid ones keep their bilinear weights, renormalised. The pixel hits when the
valid taps keep at least ``min_weight`` and the taps whose cached depth lies *in front of* the
reprojected point (an occluder) carry at most ``occluder_weight``: a point just behind the
previous frame's silhouette is a disocclusion even when a valid tap lies beside it, while taps
*behind* the point (a silhouette of the point's own object) only drop out of the fetch. An
occluder is a tap in front by more than the depth test's allowance or, when the object_id test
is on, a tap of *another* object in front by more than ``depth_tolerance * z`` plus that tap's
own slope term: the point's depth is known exactly, so over the sub-pixel distance only the other
surface's slope can close such a gap (it bounds the gap at a contact crease, which must not
count); the two-surface allowance would let another object's edge less than a pixel in front of
the point hide it.
The tolerances are relative to depth, so the tests hold the same from 1e-3 to 1e5 world units.

A static frame (|motion| <= ``STATIC_MOTION_TOLERANCE`` everywhere and, if both cameras are
given, equal intrinsics and poses) is detected: the taps are then the identity, no gather is made
and :func:`fetch` returns the history itself (or copies it into ``out``); the miss tests still
run, per pixel, without the slope term (:func:`identity_pair`). That holds only where both frames
sampled the same points: a still camera whose sub-pixel jitter changed sees each pixel's surface at
a point up to a pixel away, whose depth differs by up to the surface's slope, so such a pair needs
the general taps' slope allowance, which keeps it. Its taps (``still``, :func:`taps_kind`) are those
the general taps make at zero motion, bit for bit, made at the identity's cost: each pixel's one tap
of nonzero weight is the pixel itself (the bilinear taps' other three carry weight 0 and change
neither the renormalisation nor the occluder weight), so the pixel hits iff that tap passes the
general tests, slope allowance included; no gather is made. ``index`` (every tap the pixel itself)
and ``coords`` (the pixel centres) are shared by every such frame of a size (read-only), ``weight``
is ``(1, 0, 0, 0)`` at hits, and :func:`fetch` copies the history where the taps hit. As at the
identity, a still pair's motion (within ``STATIC_MOTION_TOLERANCE``) is read as zero, and where the
history holds +-inf at a hit the fetch returns it (the general fetch's ``inf * 0`` of the weightless
taps would give NaN). A motion that records a gradient takes the general taps (their bilinear
weights carry it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from torch import nn

from . import kernels
from .camera import Camera, pixel_grid
from .checks import (
    all_true,
    check_bool,
    check_dtype,
    check_float,
    check_range,
    check_same_device,
    check_shape,
    check_tensor,
    resolve_settings,
)
from .errors import DTypeError, SettingsError, ShapeError
from .gbuffer import GBuffer

__all__ = [
    "DEPTH_RELATIVE_TOLERANCE", "DEPTH_SLOPE_FACTOR", "NORMAL_COS_MIN", "MIN_BILINEAR_WEIGHT",
    "MAX_OCCLUDER_WEIGHT", "STATIC_MOTION_TOLERANCE", "FILTERS", "ReprojectSettings", "DEFAULT_SETTINGS",
    "native_available", "set_native", "ReprojectionTaps", "Reprojection", "geometry_dtype", "previous_coordinates",
    "is_static", "identity_pair", "identity_elements", "taps_kind", "still_taps", "reprojection_taps",
    "tap_sets_computed", "count_tap_sets",
    "check_taps_inputs", "fetch", "reproject", "motion_from_depth", "Reprojector",
]

# ------------------------------------------------------------------------------------ constants
DEPTH_RELATIVE_TOLERANCE = 0.01  # |z_cached - z_expected| allowed per unit of depth (1 %, scale-free)
DEPTH_SLOPE_FACTOR = 1.5  # extra allowance in units of the local depth change per pixel (grazing
#                           angles: a tap up to 1 px away sits on a surface that moved by ~slope)
NORMAL_COS_MIN = 0.5  # minimum n . n_prev of a valid tap (Q2RTX's A-SVGF uses 0.5)
MIN_BILINEAR_WEIGHT = 0.01  # a pixel hits only if its valid taps keep this much weight (Falcor SVGF)
MAX_OCCLUDER_WEIGHT = 0.15  # a pixel misses if taps whose cached depth lies in FRONT of it carry
#                            more bilinear weight than this (a sub-pixel disocclusion near the
#                            previous silhouette; another object's taps count with the tolerance
#                            plus their own slope only); taps behind it only drop out of the fetch
STATIC_MOTION_TOLERANCE = 1e-3  # px: a frame whose |motion| never exceeds this is static (the
#                                 rounding of a float32 renderer's motion is ~1e-4 px at 2k)
FILTERS = ("nearest", "bilinear")


@dataclass(frozen=True)
class ReprojectSettings:
    """How the history is fetched and which cache-miss tests run (each switchable)."""

    filter: str = "bilinear"  # "nearest" (1 tap) or "bilinear" (4 taps, each validated, renormalised)
    outside: bool = True  # miss where pi(p) falls outside the previous image (else clamp to edge)
    depth: bool = True  # miss where the cached depth differs from the reprojected depth
    normal: bool = True  # miss where the cached normal turned by more than acos(normal_cos)
    object_id: bool = True  # miss where the cached object id differs
    background: bool = True  # miss at background pixels now, and at background taps
    depth_tolerance: float = DEPTH_RELATIVE_TOLERANCE  # relative depth tolerance (fraction of depth)
    depth_slope: float = DEPTH_SLOPE_FACTOR  # slope allowance, multiples of the per-pixel depth change
    #   (one-sided, same-object neighbours when the object_id test is on; none at an extremum)
    normal_cos: float = NORMAL_COS_MIN  # minimum cosine between current and cached normal
    min_weight: float = MIN_BILINEAR_WEIGHT  # minimum total bilinear weight of the valid taps
    occluder_weight: float = MAX_OCCLUDER_WEIGHT  # maximum bilinear weight of the taps in front
    #                                                (occluders: module notes)

    def __post_init__(self):
        if self.filter not in FILTERS:
            raise SettingsError(f"filter: expected one of {FILTERS}, got {self.filter!r}")
        for f in fields(self):
            if f.type in ("bool", bool):
                check_bool(getattr(self, f.name), f.name)
        check_range(self.depth_tolerance, "depth_tolerance", 0.0)
        check_range(self.depth_slope, "depth_slope", 0.0)
        check_range(self.normal_cos, "normal_cos", -1.0, 1.0)
        check_range(self.min_weight, "min_weight", 0.0, 1.0, lo_open=True)
        check_range(self.occluder_weight, "occluder_weight", 0.0, 1.0)

    @property
    def slope_scale(self) -> float:
        """The depth test's slope allowance per unit of depth change per pixel: ``depth_slope``
        for bilinear (its taps lie up to 1 px from the reprojected point), half of it for nearest
        (its one tap lies within half a pixel)."""
        return self.depth_slope * (1.0 if self.filter == "bilinear" else 0.5)

    @property
    def tap_threshold(self) -> float:
        """The total weight the valid taps must keep for a hit: ``min_weight`` for bilinear; 0.5
        for nearest (its one tap has weight 1 or 0)."""
        return self.min_weight if self.filter == "bilinear" else 0.5


DEFAULT_SETTINGS = ReprojectSettings()


def native_available() -> bool:
    """True when the compiled CPU kernels are in use (built at install: :mod:`tctorch.core.kernels`)."""
    return kernels.enabled()


def set_native(enabled: bool) -> bool:
    """Switch the compiled CPU kernels on or off (e.g. to compare with the torch path); returns the old flag."""
    return kernels.set_enabled(enabled)


@dataclass(frozen=True)
class ReprojectionTaps:
    """Where and how to read a history buffer for every current pixel.

    Fields:
        index: ``(B, K, H, W)`` int64 flat index ``y * W + x`` into the previous image (per batch
            element), K = 1 (nearest) or 4 (bilinear: (x0, y0), (x0+1, y0), (x0, y0+1),
            (x0+1, y0+1)); invalid taps point at a valid tap of the same pixel (or the pixel
            itself at a miss); ``None`` for the identity.
        weight: ``(B, K, H, W)`` float (the geometry dtype), the renormalised weights of the valid
            taps, summing to 1 at a hit and 0 at a miss; ``None`` for the identity.
        valid: ``(B, 1, H, W)`` bool, True where the cache hits.
        coords: ``(B, 2, H, W)`` float, pixels (x, y), pi_{t-1}(p) in the previous image (the
            pixel centre at the identity, a view of one grid shared by every frame of that size:
            read-only; 0 where the motion was not finite).
        identity: True when the frame was detected static (no fetch needed).
        source_size: ``(H', W')`` of the previous image the taps read.
        still: True for the taps of a still pair whose jitter changed (:func:`still_taps`): the general
            taps at zero motion (``identity`` False, every field filled), each pixel reading itself;
            ``index`` and ``coords`` are then shared by every such frame of the size (read-only).
    """

    index: torch.Tensor | None
    weight: torch.Tensor | None
    valid: torch.Tensor
    coords: torch.Tensor
    identity: bool
    source_size: tuple[int, int]
    still: bool = False

    @property
    def own_pixel(self) -> bool:
        """True when every pixel reads its own pixel of the previous image (``identity`` or ``still``): a
        fetch is the history itself where the taps hit."""
        return self.identity or self.still


class Reprojection(NamedTuple):
    """Result of :func:`reproject`: ``values`` (B, C, H, W), 0 at misses; ``valid`` (B, 1, H, W) bool."""

    values: torch.Tensor
    valid: torch.Tensor
    taps: ReprojectionTaps


# ---------------------------------------------------------------------------------- helpers
def geometry_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype pixel coordinates, depths and tap weights are computed in for layers of ``dtype``:
    ``dtype`` promoted to at least float32 (bfloat16 cannot even hold 1919.5 exactly)."""
    return torch.promote_types(dtype, torch.float32)


def previous_coordinates(motion: torch.Tensor) -> torch.Tensor:
    """pi_{t-1}(p): pixel centre + backward motion.

    Args:
        motion: ``(B, 2, H, W)`` float, pixels, backward motion (x, y).
    Returns:
        ``(B, 2, H, W)`` pixels (x, y) in the previous image, dtype of ``motion`` promoted to at
        least float32. Non-finite motion gives non-finite coordinates.

    >>> previous_coordinates(torch.zeros(1, 2, 2, 3))[0, :, 1, 2].tolist()
    [2.5, 1.5]
    """
    check_float(motion, "motion")
    d = check_shape(motion, ["B", 2, "H", "W"], "motion")
    dt = geometry_dtype(motion.dtype)
    g = pixel_grid(d["H"], d["W"], dt, motion.device).permute(2, 0, 1)
    return motion.to(dt) + g


def _max_abs(x: torch.Tensor) -> float:
    """``max |x|`` in one pass without a temporary (NaN -> NaN)."""
    lo, hi = torch.aminmax(x.detach())
    return max(-float(lo), float(hi))


def is_static(motion: torch.Tensor, camera: Camera | None = None, prev_camera: Camera | None = None) -> bool:
    """True when the frame pair is static: ``max |motion| <= STATIC_MOTION_TOLERANCE`` (NaN: False)
    and, when both cameras are given, equal intrinsics, poses and image sizes (jitter ignored).

    ``motion``: ``(B, 2, H, W)`` float backward motion, pixels. The cameras are compared first;
    the compiled scan of the motion stops at the first moving block, so a moving frame costs next
    to nothing (the torch path reads it all). A ``meta`` tensor has no values: its frame is never
    static (the taps then take the general path, whose shapes are those of any moving frame).
    A ``motion`` of another shape or a non-float dtype raises (``ShapeError`` / ``DTypeError``).
    """
    check_dtype(check_tensor(motion, "motion"), [torch.float16, torch.bfloat16, torch.float32, torch.float64], "motion")
    check_shape(motion, ["B", 2, "H", "W"], "motion")
    if motion.device.type == "meta":
        return False
    if camera is not None and prev_camera is not None:
        a, b = camera, prev_camera
        if (a.width, a.height, a.orthographic) != (b.width, b.height, b.orthographic) or len(a) != len(b):
            return False
        if not (torch.equal(a.intrinsics, b.intrinsics) and torch.equal(a.view_from_world, b.view_from_world)):
            return False
    if motion.dtype in (torch.float32, torch.float64) and motion.is_contiguous() and kernels.usable(motion.detach()):
        return kernels.all_within(motion.detach(), STATIC_MOTION_TOLERANCE)
    return _max_abs(motion) <= STATIC_MOTION_TOLERANCE


def identity_pair(motion: torch.Tensor, camera: Camera | None = None, prev_camera: Camera | None = None) -> bool:
    """True when the frame pair's taps are the identity: :func:`is_static` and, when both cameras are
    given, equal sub-pixel jitters (``camera.jitter``, pixels). A still camera whose jitter changed
    samples every pixel at another point of its surface (up to a pixel away), so the identity's
    depth test without the slope allowance would refuse the history on every slope; its pair takes
    the general taps, whose zero motion reads the pixel itself with that allowance.

    ``motion``: ``(B, 2, H, W)`` float backward motion, pixels (as for :func:`is_static`).
    """
    if camera is not None and prev_camera is not None and not torch.equal(camera.jitter, prev_camera.jitter):
        return False
    return is_static(motion, camera, prev_camera)


def taps_kind(motion: torch.Tensor, camera: Camera | None = None, prev_camera: Camera | None = None) -> str:
    """Which taps the frame pair takes: ``"identity"`` (:func:`identity_pair`), ``"still"`` (:func:`is_static`
    with the cameras' jitters different: :func:`still_taps`, the general taps at zero motion made without a
    gather) or ``"general"`` (a moving pair, and a still one whose motion records a gradient).

    ``motion``: ``(B, 2, H, W)`` float backward motion, pixels (as for :func:`is_static`).
    """
    if not is_static(motion, camera, prev_camera):
        return "general"
    if camera is None or prev_camera is None or torch.equal(camera.jitter, prev_camera.jitter):
        return "identity"
    return "general" if motion.requires_grad and torch.is_grad_enabled() else "still"


def identity_elements(motion: torch.Tensor, camera: Camera | None = None,
                      prev_camera: Camera | None = None, jitter: bool = True) -> torch.Tensor:
    """``(B,)`` bool: :func:`identity_pair`'s test per batch element (its motion still, its cameras' intrinsics,
    pose and jitter equal; NaN motion: False), for a technique whose per-pixel decision must not depend on
    the other elements of a batch (the batch's taps are the identity only when every element is);
    ``jitter=False``: :func:`is_static`'s per element (the jitter ignored: the scene and the view still).

    ``motion``: ``(B, 2, H, W)`` float backward motion, pixels; the cameras ``B`` or 1 (broadcast).
    """
    b = motion.shape[0]
    if b == 1:  # the pair's own test (its compiled scan stops at the first moving block)
        one = identity_pair(motion, camera, prev_camera) if jitter else is_static(motion, camera, prev_camera)
        return torch.full((1,), one, dtype=torch.bool, device=motion.device)
    m = motion.detach().reshape(b, -1)
    still = (m.abs() <= STATIC_MOTION_TOLERANCE).all(1)  # NaN compares False
    if camera is not None and prev_camera is not None:
        a, p = camera, prev_camera
        if (a.width, a.height, a.orthographic) != (p.width, p.height, p.orthographic):
            return torch.zeros(b, dtype=torch.bool, device=motion.device)
        pairs = [(a.intrinsics, p.intrinsics), (a.view_from_world, p.view_from_world)]
        for x, y in pairs + ([(a.jitter, p.jitter)] if jitter else []):
            x, y = torch.broadcast_tensors(x, y)
            same = (x == y).reshape(x.shape[0], -1).all(1).to(motion.device)
            still &= same.expand(b) if same.shape[0] == 1 else same
    return still


def _depth_slope(z: torch.Tensor, ids: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, 1, H, W)`` local depth change per pixel, ``|dz/dx| + |dz/dy|``, one-sided minimum.

    Per axis, the smaller of the forward and backward differences follows the surface the pixel
    is on, not the depth jump at a silhouette (which must stay a miss). A neighbour counts only
    if its depth is finite and (when ``ids`` ``(B, 1, H, W)`` are given) it shows the same
    object; a pixel that is a depth extremum along the axis (both differences counted, opposite
    signs: a thin pole, a ridge) has no slope there. Non-finite -> 0.
    """
    zero = torch.zeros((), dtype=z.dtype, device=z.device)
    inf = torch.tensor(float("inf"), dtype=z.dtype, device=z.device)

    def axis(dim: int) -> torch.Tensor:
        n = z.shape[dim]
        if n < 2:
            return torch.zeros_like(z)
        d = z.narrow(dim, 1, n - 1) - z.narrow(dim, 0, n - 1)  # z[k+1] - z[k]
        ok = torch.isfinite(d)
        if ids is not None:
            ok = ok & (ids.narrow(dim, 1, n - 1) == ids.narrow(dim, 0, n - 1))
        d = torch.where(ok, d, zero)
        pad_shape = list(z.shape)
        pad_shape[dim] = 1
        dpad = zero.expand(pad_shape)
        opad = torch.zeros(pad_shape, dtype=torch.bool, device=z.device)
        fwd, bwd = torch.cat((d, dpad), dim), torch.cat((dpad, d), dim)
        fok, bok = torch.cat((ok, opad), dim), torch.cat((opad, ok), dim)
        m = torch.minimum(torch.where(fok, fwd.abs(), inf), torch.where(bok, bwd.abs(), inf))
        ext = fok & bok & (((fwd > 0) & (bwd < 0)) | ((fwd < 0) & (bwd > 0)))
        return torch.where(ext | ~torch.isfinite(m), zero, m)

    return axis(3) + axis(2)


def _required(layer: torch.Tensor | None, what: str, test: str) -> torch.Tensor:
    if layer is None:
        raise SettingsError(f"the {test!r} test needs {what}; provide it or pass "
                            f"ReprojectSettings({test}=False)")
    return layer


def check_taps_inputs(current: GBuffer, previous: GBuffer, s: ReprojectSettings):
    """``(B, H, W, H', W')`` of a frame pair whose taps are to be computed under ``s``, after checking what
    :func:`reprojection_taps` needs (GBuffers, ``motion``, equal batches, one device, each enabled test's
    layers); raises the error it would (for a technique that computes its taps in a pass of its own)."""
    if not isinstance(current, GBuffer) or not isinstance(previous, GBuffer):
        raise DTypeError(f"current and previous: expected GBuffer, got {type(current).__name__} "
                         f"and {type(previous).__name__}")
    motion = current.motion
    if motion is None:
        raise SettingsError("current.motion is required for reprojection")
    b, h, w = current.shape
    pb, ph, pw = previous.shape
    if pb != b:
        raise ShapeError(f"previous: expected batch {b} like current, got {pb}")
    named = [("current." + k, v) for k, v in current.items()] + [("previous." + k, v) for k, v in previous.items()]
    check_same_device(*named)
    if s.depth:
        _required(current.prev_depth, "current.prev_depth", "depth")
        _required(previous.depth, "previous.depth", "depth")
    if s.normal:
        _required(current.normal, "current.normal", "normal")
        _required(previous.normal, "previous.normal", "normal")
    if s.object_id:
        _required(current.object_id, "current.object_id", "object_id")
        _required(previous.object_id, "previous.object_id", "object_id")
    return b, h, w, ph, pw


def _flat(x: torch.Tensor) -> torch.Tensor:
    b, c = x.shape[:2]
    return x.reshape(b, c, -1)


def _gather(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``src`` (B, C, N) at ``index`` (B, 1, M) -> (B, C, M)."""
    return torch.gather(src, 2, index.expand(src.shape[0], src.shape[1], index.shape[2]))


# ---------------------------------------------------------------------------------- the taps
_TAP_SETS = [0]  # reprojection_taps calls that computed a set, since import (tap_sets_computed)


def tap_sets_computed() -> int:
    """How many sets of taps :func:`reprojection_taps` has computed in this process so far (an int that
    only grows): the difference over a frame counts the reprojections its techniques made, shared
    (:meth:`Frame.taps <tctorch.core.frame.Frame.taps>`) or their own (:class:`tctorch.pipeline.FrameRecord`)."""
    return _TAP_SETS[0]


def count_tap_sets(n: int = 1) -> None:
    """Count ``n`` sets of taps computed outside :func:`reprojection_taps` (a technique's own pass), so that
    :func:`tap_sets_computed` (which the frame pipeline's records read) stays the number of reprojections."""
    _TAP_SETS[0] += int(n)


def reprojection_taps(current: GBuffer, previous: GBuffer, settings: ReprojectSettings | None = None,
                      camera: Camera | None = None, prev_camera: Camera | None = None) -> ReprojectionTaps:
    """Validated history taps of every current pixel (see the module table for the layers read).

    Args:
        current: this frame's G-buffer, ``(B, ., H, W)``; ``motion`` required.
        previous: the previous frame's G-buffer, ``(B, ., H', W')`` (the history's size).
        settings: :class:`ReprojectSettings` (default: all tests on, bilinear).
        camera, prev_camera: optional; when both are given, the taps are the identity only if
            they are also equal (intrinsics, pose and jitter: :func:`identity_pair`); a still pair
            whose jitters differ gets :func:`still_taps` (:func:`taps_kind`).
    Returns:
        :class:`ReprojectionTaps`; ``valid`` is False at every miss (outside, disocclusion,
        normal or id change, background, non-finite motion).

    >>> gb = GBuffer(hit=torch.ones(2, 1, 4, 5, dtype=torch.bool), motion=torch.zeros(2, 2, 4, 5))
    >>> reprojection_taps(gb, gb, ReprojectSettings(depth=False, normal=False, object_id=False)).valid.shape
    torch.Size([2, 1, 4, 5])
    """
    s = DEFAULT_SETTINGS if settings is None else settings
    if not isinstance(s, ReprojectSettings):
        raise DTypeError(f"settings: expected ReprojectSettings, got {type(s).__name__}")
    b, h, w, ph, pw = check_taps_inputs(current, previous, s)
    count_tap_sets()
    motion = current.motion
    gdt = geometry_dtype(motion.dtype)
    kind = taps_kind(motion, camera, prev_camera) if (ph, pw) == (h, w) and motion.numel() > 0 else "general"
    if b * h * w == 0:
        kind = "identity"
    if kind == "identity":
        return _identity_taps(current, previous, s, gdt)
    if kind == "still":
        return _still_taps(current, previous, s, gdt)

    if kernels.size_ok(h * w, ph * pw) and kernels.usable(motion, *(t for _, t in current.items()),
                                                          *(t for _, t in previous.items())):
        index, weight, valid, coords = kernels.gbuffer_taps(current, previous, s, gdt)
        return ReprojectionTaps(index, weight, valid, coords, False, (ph, pw))
    coords = previous_coordinates(motion)
    qx, qy = coords[:, 0:1], coords[:, 1:2]
    finite = torch.isfinite(qx) & torch.isfinite(qy)
    qx = torch.where(finite, qx, 0.0)
    qy = torch.where(finite, qy, 0.0)
    valid = finite
    if s.outside:
        valid = valid & (qx >= 0) & (qx <= pw) & (qy >= 0) & (qy <= ph)

    if s.filter == "nearest":
        xs = [qx.floor()]
        ys = [qy.floor()]
        ws = [torch.ones_like(qx)]
        combos = [(0, 0)]
    else:
        fx0 = (qx - 0.5).floor()
        fy0 = (qy - 0.5).floor()
        tx = qx - 0.5 - fx0
        ty = qy - 0.5 - fy0
        xs = [fx0, fx0 + 1]
        ys = [fy0, fy0 + 1]
        ws = None
        wx = [1 - tx, tx]
        wy = [1 - ty, ty]
        combos = [(0, 0), (1, 0), (0, 1), (1, 1)]

    # current-pixel quantities for the tests
    cur_hit = current.hit if s.background else None
    if s.depth:
        z_exp = current.prev_depth.to(gdt)
        slope_scale = s.slope_scale
        allow = z_exp.abs() * s.depth_tolerance
        prev_z = _flat(previous.depth.to(gdt))
        if slope_scale > 0:
            # the larger slope of the two surfaces compared: ours (from prev_depth on this grid)
            # and the tap's (from the previous depth buffer), so a crease is not an occluder
            cur_ids = current.object_id if s.object_id else None
            cur_slope = (slope_scale * _depth_slope(z_exp, cur_ids)).reshape(b, 1, -1)
            prev_slope = _flat(slope_scale * _depth_slope(previous.depth.to(gdt),
                                                          previous.object_id if s.object_id else None))
        allow = allow.reshape(b, 1, -1)
    if s.normal:
        n_cur = current.normal.to(gdt)
        prev_n = _flat(previous.normal.to(gdt))
    if s.object_id:
        id_cur = current.object_id
        prev_id = _flat(previous.object_id)
    if s.background:
        prev_hit = _flat(previous.hit)
        if cur_hit is not None:
            valid = valid & cur_hit

    idx_list, w_list, ok_list, occ_list = [], [], [], []
    for cx, cy in combos:
        x, y = xs[cx], ys[cy]
        inb = (x >= 0) & (x <= pw - 1) & (y >= 0) & (y <= ph - 1)
        xi = x.clamp(0, pw - 1).long()
        yi = y.clamp(0, ph - 1).long()
        idx = (yi * pw + xi).reshape(b, 1, -1)
        ok = inb.reshape(b, 1, -1) if s.outside else torch.ones_like(inb).reshape(b, 1, -1)
        if s.depth:
            zt = _gather(prev_z, idx)
            ze = z_exp.reshape(b, 1, -1)
            dz = zt - ze
            allow_k = allow
            allow_o = allow  # another object's tap: its own slope only (see the module notes)
            if slope_scale > 0:
                tap_slope = _gather(prev_slope, idx)
                allow_k = allow + torch.maximum(cur_slope, tap_slope)
                allow_o = allow + tap_slope
            zok = (dz.abs() <= allow_k) | (zt == ze)
            ok = ok & zok
            occ = ~zok & (dz < 0)
        if s.normal:
            nt = _gather(prev_n, idx)
            ok = ok & ((nt * n_cur.reshape(b, 3, -1)).sum(1, keepdim=True) >= s.normal_cos)
        if s.object_id:
            same_id = _gather(prev_id, idx) == id_cur.reshape(b, 1, -1)
            ok = ok & same_id
            if s.depth:
                occ = occ | (~same_id & (dz < -allow_o))
        if s.depth:
            occ_list.append(occ.reshape(b, 1, h, w))
        if s.background:
            ok = ok & _gather(prev_hit, idx)
        idx_list.append(idx)
        ok_list.append(ok.reshape(b, 1, h, w))
        if ws is None:
            w_list.append(wx[cx] * wy[cy])
        else:
            w_list.append(ws[0])

    index = torch.cat(idx_list, 1).reshape(b, len(combos), h, w)
    ok = torch.cat(ok_list, 1)
    weight = torch.cat(w_list, 1)
    if occ_list:
        occ_w = torch.where(torch.cat(occ_list, 1), weight, 0.0).sum(1, keepdim=True)
        valid = valid & (occ_w <= s.occluder_weight)
    weight = torch.where(ok, weight, 0.0)
    total = weight.sum(1, keepdim=True)
    valid = valid & (total >= s.tap_threshold)
    weight = torch.where(valid, weight / torch.where(valid, total, 1.0), 0.0)
    # Invalid taps read the strongest valid tap (weight 0), so nothing invalid is ever read.
    if len(combos) > 1:
        best = weight.argmax(1, keepdim=True)
        best_idx = torch.gather(index, 1, best)
        index = torch.where(weight > 0, index, best_idx)
    coords = torch.cat((qx, qy), 1)
    return ReprojectionTaps(index, weight, valid, coords, False, (ph, pw))


@functools.lru_cache(maxsize=4)
def _centres(h: int, w: int, dtype: torch.dtype, device) -> torch.Tensor:
    """``(2, H, W)`` the pixel centres (:func:`~tctorch.core.camera.pixel_grid`, channel first), made once
    per size: every static frame's identity taps share it as their coordinates (read-only)."""
    return pixel_grid(h, w, dtype, device).permute(2, 0, 1)


def _pixel_valid(current: GBuffer, previous: GBuffer, s: ReprojectSettings, gdt, slope: bool) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: each pixel's own tap (the same pixel of the previous frame) through the tests of
    ``s``, no gather. ``slope`` False: the identity's tests (in the layers' dtype, no slope term); True: those of
    the general taps at zero motion (in the geometry dtype ``gdt``, the depth test's slope allowance included:
    the still pair's, module notes)."""
    b, h, w = current.shape
    dev = current.hit.device
    read = [t for t, on in ((current.prev_depth, s.depth), (previous.depth, s.depth), (current.normal, s.normal),
                            (previous.normal, s.normal)) if on]
    if gdt in (torch.float32, torch.float64) and all(t.dtype == gdt for t in read) and kernels.size_ok(h * w) \
            and kernels.usable(current.motion, *(t for _, t in current.items()), *(t for _, t in previous.items())):
        # one compiled pass, the same comparisons in the same order (the taps kernel's identity mode, with the
        # general depth test's slope terms for a still pair, writing the valid plane alone)
        valid = torch.empty(b, 1, h, w, dtype=torch.bool, device=dev)
        args, keep = kernels.reprojection_args(lambda name: kernels.kernel_layer(getattr(current, name), gdt),
                                               lambda name: kernels.kernel_layer(getattr(previous, name), gdt),
                                               s, (h, w), identity=not slope, still=slope)
        kernels.taps(args, gdt, (None, None, valid.view(torch.uint8), None))
        del keep
        return valid
    valid = torch.ones(b, 1, h, w, dtype=torch.bool, device=dev)
    if s.background:
        valid = valid & current.hit & previous.hit
    if s.depth:
        ze, zt = current.prev_depth, previous.depth
        if slope:
            ze, zt = ze.to(gdt), zt.to(gdt)
        allow = ze.abs() * s.depth_tolerance
        if slope and s.slope_scale > 0:
            # the larger slope of the two surfaces compared, as the general taps' depth test
            cur_slope = s.slope_scale * _depth_slope(ze, current.object_id if s.object_id else None)
            prev_slope = s.slope_scale * _depth_slope(zt, previous.object_id if s.object_id else None)
            allow = allow + torch.maximum(cur_slope, prev_slope)
        valid = valid & (((zt - ze).abs() <= allow) | (zt == ze))
    if s.normal:
        if slope:  # the general taps' form: the tap's normal times this pixel's, over (B, 3, H * W)
            dot = (previous.normal.to(gdt).reshape(b, 3, -1) * current.normal.to(gdt).reshape(b, 3, -1)).sum(1)
            valid = valid & (dot >= s.normal_cos).reshape(b, 1, h, w)
        else:
            valid = valid & ((current.normal * previous.normal).sum(1, keepdim=True) >= s.normal_cos)
    if s.object_id:
        valid = valid & (current.object_id == previous.object_id)
    return valid


def _identity_taps(current: GBuffer, previous: GBuffer, s: ReprojectSettings, gdt) -> ReprojectionTaps:
    """Per-pixel tests at the same pixel, no gather (the static-frame fast path)."""
    b, h, w = current.shape
    coords = _centres(h, w, gdt, current.hit.device).expand(b, 2, h, w)
    return ReprojectionTaps(None, None, _pixel_valid(current, previous, s, gdt, False), coords, True, (h, w))


@functools.lru_cache(maxsize=2)
def _pixel_taps(b: int, k: int, h: int, w: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(index (B, K, H, W) int64, coords (B, 2, H, W) dtype)``, contiguous: every tap the pixel itself, the
    coordinates its centre (those of the general taps at zero motion), made once per shape and shared by
    every still pair's taps of it (read-only)."""
    index = torch.arange(h * w, dtype=torch.int64, device=device).view(1, 1, h, w).expand(b, k, h, w).contiguous()
    return index, _centres(h, w, dtype, device).expand(b, 2, h, w).contiguous()


def still_taps(valid: torch.Tensor, settings: ReprojectSettings | None = None,
               dtype: torch.dtype = torch.float32) -> ReprojectionTaps:
    """The taps of a still pair whose jitter changed (:func:`taps_kind` ``"still"``) from its hit mask: what the
    general taps make at zero motion, where every tap reads the pixel itself and the first has weight 1 at
    a hit (module notes).

    Args:
        valid: ``(B, 1, H, W)`` bool, the pixels whose own tap passes the general tests (slope allowance
            included); held by the taps, not copied.
        settings: the :class:`ReprojectSettings` the mask was made under (its filter gives K).
        dtype: the geometry dtype of the weights and coordinates (:func:`geometry_dtype`).
    Returns:
        :class:`ReprojectionTaps` with ``still`` True: ``index`` ``(B, K, H, W)`` int64 the pixel's flat index
        and ``coords`` ``(B, 2, H, W)`` its centre (pixels), both shared (read-only); ``weight`` ``(B, K, H, W)``
        ``dtype``, 1 at the first tap of a hit, else 0; ``source_size`` ``(H, W)``.

    >>> still_taps(torch.ones(1, 1, 2, 3, dtype=torch.bool)).weight[0, :, 0, 0].tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    s = DEFAULT_SETTINGS if settings is None else settings
    if not isinstance(s, ReprojectSettings):
        raise DTypeError(f"settings: expected ReprojectSettings, got {type(s).__name__}")
    check_dtype(valid, [torch.bool], "valid")
    d = check_shape(valid, ["B", 1, "H", "W"], "valid")
    if dtype not in (torch.float32, torch.float64):
        raise DTypeError(f"dtype: expected a geometry dtype (torch.float32 or torch.float64), got {dtype}")
    b, h, w = d["B"], d["H"], d["W"]
    k = 1 if s.filter == "nearest" else 4
    index, coords = _pixel_taps(b, k, h, w, dtype, valid.device)
    weight = torch.empty(b, k, h, w, dtype=dtype, device=valid.device)
    weight[:, 1:].zero_()
    weight[:, 0:1].copy_(valid)
    return ReprojectionTaps(index, weight, valid, coords, False, (h, w), True)


def _still_taps(current: GBuffer, previous: GBuffer, s: ReprojectSettings, gdt) -> ReprojectionTaps:
    """The general taps at zero motion without a gather (a still pair whose jitter changed): each pixel's own
    tap through the general tests, the slope allowance included."""
    return still_taps(_pixel_valid(current, previous, s, gdt, True), s, gdt)


# ---------------------------------------------------------------------------------- the fetch
def fetch(history: torch.Tensor, taps: ReprojectionTaps, out: torch.Tensor | None = None) -> torch.Tensor:
    """The history read through ``taps``.

    Args:
        history: ``(B, C, H', W')`` float, any units: the previous frame's cached values (the
            size of ``previous`` when the taps were made). NaN/Inf in pixels that are not read
            never reach the result.
        taps: from :func:`reprojection_taps`.
        out: optional ``(B, C, H, W)`` tensor of the history's dtype to write into.
    Returns:
        ``(B, C, H, W)``, dtype of ``history``: the (renormalised bilinear or nearest) cached
        value at hits, 0 at misses. At the identity taps: ``history`` itself (or ``out`` holding
        a copy), with misses set to 0 only when ``out`` is given or some pixel misses. At a still
        pair's taps (``still``): the history copied where they hit, 0 elsewhere (no gather).
        Differentiable w.r.t. ``history`` and, through the bilinear weights of taps made from a
        ``motion`` that requires a gradient, w.r.t. the motion.

    >>> gb = GBuffer(hit=torch.ones(1, 1, 2, 2, dtype=torch.bool), motion=torch.full((1, 2, 2, 2), 0.5))
    >>> t = reprojection_taps(gb, gb, ReprojectSettings(depth=False, normal=False, object_id=False))
    >>> fetch(torch.arange(4.0).reshape(1, 1, 2, 2), t)[0, 0].tolist()
    [[1.5, 2.0], [2.5, 3.0]]
    """
    check_float(history, "history")
    if not isinstance(taps, ReprojectionTaps):
        raise DTypeError(f"taps: expected ReprojectionTaps, got {type(taps).__name__}")
    b, _, h, w = taps.valid.shape
    d = check_shape(history, [b, "C", "H", "W"], "history")
    check_same_device(("history", history), ("taps.valid", taps.valid))
    c = d["C"]
    if out is not None:
        check_shape(out, [b, c, h, w], "out")
        if out.dtype != history.dtype:
            raise DTypeError(f"out: expected dtype {history.dtype} like history, got {out.dtype}")
    zero = torch.zeros((), dtype=history.dtype, device=history.device)
    if (d["H"], d["W"]) != tuple(taps.source_size):
        raise ShapeError(f"history: expected (H, W) = {tuple(taps.source_size)} (the previous "
                         f"G-buffer's size), got {(d['H'], d['W'])}")
    if taps.identity:
        if out is None:
            if all_true(taps.valid):
                return history
            return torch.where(taps.valid, history, zero)
        if history.dtype in (torch.float32, torch.float64) and out.is_contiguous() and kernels.usable(history, out) \
                and history.data_ptr() != out.data_ptr():  # one pass instead of a copy and a broadcast fill
            return kernels.masked_copy(history.contiguous(), taps.valid.contiguous(), out)
        out.copy_(history)
        if not all_true(taps.valid):
            out.masked_fill_(~taps.valid.expand_as(out), 0)
        return out
    if taps.still:  # every tap reads the pixel itself, the first with weight 1 at a hit: a masked copy
        res = out if (out is not None and out.is_contiguous()) else \
            torch.empty(b, c, h, w, dtype=history.dtype, device=history.device)
        if history.dtype in (torch.float32, torch.float64) and kernels.usable(history, res) \
                and history.data_ptr() != res.data_ptr():
            kernels.masked_copy(history.contiguous(), taps.valid.contiguous(), res)
        else:
            res = torch.where(taps.valid, history, zero)
        if out is not None and res is not out:
            return out.copy_(res)
        return res
    if history.dtype in (torch.float32, torch.float64) and kernels.size_ok(h * w, d["H"] * d["W"]) \
            and kernels.usable(history, taps.valid, taps.weight):  # a weight with a gradient: torch
        res = out if (out is not None and out.is_contiguous()) else \
            torch.empty(b, c, h, w, dtype=history.dtype, device=history.device)
        kernels.fetch(history.contiguous(), taps.index.contiguous(), taps.weight.to(history.dtype).contiguous(),
                      taps.valid.contiguous().view(torch.uint8), res)
        if out is not None and res is not out:
            out.copy_(res)
            return out
        return res
    src = _flat(history)
    k = taps.index.shape[1]
    wts = taps.weight.to(history.dtype)
    res = None
    for i in range(k):
        g = _gather(src, taps.index[:, i:i + 1].reshape(b, 1, -1)).reshape(b, c, h, w)
        term = g * wts[:, i:i + 1]
        res = term if res is None else res + term
    res = torch.where(taps.valid, res, zero)
    if out is not None:
        return out.copy_(res)
    return res


def reproject(history: torch.Tensor, current: GBuffer, previous: GBuffer,
              settings: ReprojectSettings | None = None, camera: Camera | None = None,
              prev_camera: Camera | None = None, out: torch.Tensor | None = None) -> Reprojection:
    """Reverse-reproject ``history`` into the current frame: :func:`reprojection_taps` + :func:`fetch`.

    Args:
        history: ``(B, C, H', W')`` float, the previous frame's cached values.
        current, previous: G-buffers of this and of the history's frame (module table).
        settings, camera, prev_camera: as :func:`reprojection_taps`.
        out: optional output buffer, ``(B, C, H, W)``.
    Returns:
        ``Reprojection(values (B, C, H, W) with 0 at misses, valid (B, 1, H, W) bool, taps)``.

    >>> gb = GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 4, 4))
    >>> s = ReprojectSettings(depth=False, normal=False, object_id=False)
    >>> reproject(torch.rand(1, 3, 4, 4), gb, gb, s).values.shape
    torch.Size([1, 3, 4, 4])
    """
    check_tensor(history, "history")
    taps = reprojection_taps(current, previous, settings, camera, prev_camera)
    return Reprojection(fetch(history, taps, out), taps.valid, taps)


# ------------------------------------------------------------------------ camera-only motion
def motion_from_depth(depth: torch.Tensor, camera: Camera, prev_camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Backward motion and previous-view depth of a static scene seen by two cameras.

    The point seen at pixel centre ``p`` (its ray passes through ``p + camera.jitter``) is
    back-projected with ``depth``, moved into ``prev_camera``'s view space by the float64
    relative transform ``prev_camera.view_from_view(camera)`` and projected (no jitter), so
    ``motion = q_prev - (p + jitter)`` is jitter-free: zero for equal poses. Use it for stereo or
    depth of field with the other view as "previous".

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z of ``camera``, world units; ``+inf`` (or any
            non-finite / non-positive value) at background.
        camera, prev_camera: ``B`` (or 1, broadcast) cameras of size ``W x H``.
    Returns:
        ``motion`` ``(B, 2, H, W)`` pixels (0 at background) and ``prev_depth`` ``(B, 1, H, W)``
        view z in ``prev_camera``, world units (``+inf`` at background, and where the point is
        at or behind ``prev_camera``'s eye, where its motion is 0 too); dtype of ``depth``
        (computed in at least float32).

    >>> cam = Camera.from_fov(60.0, 4, 3)
    >>> m, z = motion_from_depth(torch.ones(1, 1, 3, 4), cam, cam)
    >>> m.abs().max().item(), z.shape
    (0.0, torch.Size([1, 1, 3, 4]))
    """
    check_float(depth, "depth")
    d = check_shape(depth, ["B", 1, "H", "W"], "depth")
    for name, c in (("camera", camera), ("prev_camera", prev_camera)):
        if not isinstance(c, Camera):
            raise DTypeError(f"{name}: expected a tctorch.Camera, got {type(c).__name__}")
        if (c.height, c.width) != (d["H"], d["W"]):
            raise ShapeError(f"{name}: expected image size {(d['H'], d['W'])} like depth, got {(c.height, c.width)}")
        if len(c) not in (1, d["B"]):
            raise ShapeError(f"{name}: expected 1 or {d['B']} cameras, got {len(c)}")
    b, h, w = d["B"], d["H"], d["W"]
    dev = depth.device
    camera, prev_camera = camera.to(dev), prev_camera.to(dev)
    if len(camera) != b:
        camera = Camera.stack([camera] * b) if b > 0 else camera
    if len(prev_camera) != b:
        prev_camera = Camera.stack([prev_camera] * b) if b > 0 else prev_camera
    if camera.orthographic != prev_camera.orthographic:
        raise SettingsError("motion_from_depth: camera and prev_camera must share the projection kind")
    gdt = geometry_dtype(depth.dtype)
    if b * h * w == 0:
        return depth.new_zeros(b, 2, h, w), depth.new_full((b, 1, h, w), float("inf"))
    m = prev_camera.view_from_view(camera)
    eye = torch.eye(4, dtype=m.dtype, device=dev)
    dm = (m - eye).to(gdt)
    kp, kc = prev_camera.intrinsics.to(gdt), camera.intrinsics.to(gdt)
    dk = kp - kc
    if depth.dtype == gdt and kernels.usable(depth) and kernels.size_ok(h * w):
        # the fused kernel: the same operations per pixel, one pass (the cameras' values made
        # here in gdt exactly as below)
        params = torch.cat((camera.jitter.to(gdt), kc[:, 0, 0:1], kc[:, 1, 1:2], kc[:, 0, 2:3], kc[:, 1, 2:3],
                            kc[:, 0, 1:2], dm[:, :3, :].reshape(b, 12), kp[:, 0, 0:1], kp[:, 0, 1:2], kp[:, 1, 1:2],
                            dk[:, 0, 0:3], dk[:, 1, 1:3]), 1).contiguous()
        motion = torch.empty(b, 2, h, w, dtype=gdt)
        prev_depth = torch.empty(b, 1, h, w, dtype=gdt)
        kernels.motion_from_depth(depth.contiguous(), params, camera.orthographic, motion, prev_depth)
        return motion, prev_depth
    z = depth[:, 0].to(gdt)
    fg = torch.isfinite(z) & (z > 0)
    z = torch.where(fg, z, 1.0)
    g = pixel_grid(h, w, gdt, dev)[None] + camera.jitter.to(gdt)[:, None, None, :]
    uv = camera.pixel_to_view(g, torch.ones_like(z))[..., :2]  # x/z, y/z (ortho: x, y)
    # The motion is formed as a difference (project(X + dX) - project(X)) from the small
    # relative transform D = M - I, so its rounding error scales with the motion, not with the
    # pixel coordinates or the scene's distance from the origin: equal cameras give exactly 0
    # (dm = M - I, made above).

    def bview(t):
        return t.view(b, 1, 1)

    if camera.orthographic:
        x_view = torch.stack((uv[..., 0], uv[..., 1], z), -1)
    else:
        x_view = torch.stack((uv[..., 0] * z, uv[..., 1] * z, z), -1)
    dx = (x_view.reshape(b, -1, 3) @ dm[:, :3, :3].transpose(1, 2) + dm[:, None, :3, 3]).reshape(b, h, w, 3)
    zp = z + dx[..., 2]
    if prev_camera.orthographic:
        du, dv = dx[..., 0], dx[..., 1]
        ok = fg
    else:
        du = (dx[..., 0] - uv[..., 0] * dx[..., 2]) / zp
        dv = (dx[..., 1] - uv[..., 1] * dx[..., 2]) / zp
        ok = fg & (zp > 0)
    mx = bview(kp[:, 0, 0]) * du + bview(kp[:, 0, 1]) * dv \
        + bview(dk[:, 0, 0]) * uv[..., 0] + bview(dk[:, 0, 1]) * uv[..., 1] + bview(dk[:, 0, 2])
    my = bview(kp[:, 1, 1]) * dv + bview(dk[:, 1, 1]) * uv[..., 1] + bview(dk[:, 1, 2])
    motion = torch.where(ok[:, None], torch.stack((mx, my), 1), 0.0)
    prev_depth = torch.where(ok, zp, float("inf"))[:, None]
    return motion.to(depth.dtype).contiguous(), prev_depth.to(depth.dtype)


# ---------------------------------------------------------------------------------- module
class Reprojector(nn.Module):
    """``nn.Module`` holding :class:`ReprojectSettings`; ``forward(...) == reproject(..., settings)``."""

    def __init__(self, settings: ReprojectSettings | None = None, **kwargs):
        super().__init__()
        self.settings = resolve_settings(ReprojectSettings, settings, kwargs, exclusive="Reprojector")

    def forward(self, history: torch.Tensor, current: GBuffer, previous: GBuffer,
                camera: Camera | None = None, prev_camera: Camera | None = None,
                out: torch.Tensor | None = None) -> Reprojection:
        return reproject(history, current, previous, self.settings, camera, prev_camera, out)

    def extra_repr(self) -> str:
        return repr(self.settings)
