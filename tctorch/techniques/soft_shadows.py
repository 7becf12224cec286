"""Soft shadows of a rectangular area light: PCSS, and temporal light sampling (Scherzer et al. 2009).

API summary (images ``(B, C, H, W)``; dtype and device follow the receiver points):

* :class:`RectArea` — the light's parallelogram ``corner + a edge_u + b edge_v`` (world units;
  zero edges make a point light); :meth:`RectArea.of` reads any object with those three fields
  (``data_gen.scene.RectLight``).
* :func:`light_sample` — the ``(u, v)`` of frame ``k``'s point on the light (Halton(2, 3)).
* :func:`pcss` ``(points or GBuffer, shadow_map, light, settings)`` -> :class:`PCSSResult`:
  percentage-closer soft shadows (Fernando 2005): blocker search, penumbra estimate,
  variable-width PCF; presets ``"PCSS-16"`` (16 blocker + 16 filter samples) and ``"PCSS-32"``.
* :func:`sample_visibility` — the hard shadow of one light point (the map's eye) with the same
  depth test, for temporal and brute-force light sampling.
* :func:`moving_region` — receivers whose blocker-search region sees texels of moving objects.
* :func:`kernel_uv` — PCSS's interleaved stratified kernels; :func:`standard_error` — the gate's measure.
* :class:`TemporalSoftShadows` (settings :class:`TemporalSoftSettings`) — the temporal technique
  on the frame protocol: ``update(frame, shadow_map, light[, centre_map])`` -> ``(B, 1, H, W)`` visibility.

Shadow maps. Every map is a perspective (``"spot"``) :class:`~tctorch.techniques.shadows.ShadowMap`
whose eye lies on the light and whose view axis is the light's normal (the light's plane is the
map's ``z = 0`` plane); a renderer makes one per light point (``data_gen``: a ``SpotLight`` at the
point, along the light's normal). Outside the map's image or cone nothing is known to block, so
receivers there are lit (the map is expected to hold every occluder).

Geometry (light view: the map camera's view space, x right, y down, z along the light's normal).
A receiver ``R`` at depth ``z_r`` and a light point ``L`` (``L_z = 0``) are joined by a segment
that crosses depth ``z`` at the image-plane position ``R_xy / z_r + L_xy (1 / z - 1 / z_r)``: the
receiver's own projection moved by the light point scaled by ``k(z) = 1 / z - 1 / z_r``. So the
blockers of ``R`` at depth ``z`` lie in the light's shape scaled by ``k(z)`` around ``R``'s
projection, and PCSS's kernels are points of the light itself, scaled: the blocker search by
``k(near_fraction z_r)`` (blockers nearer the light than ``near_fraction z_r`` are not searched),
the filter by ``k(z_b)`` at the mean blocker depth ``z_b`` (the exact kernel for a planar occluder
parallel to the light). The penumbra width is ``w = size (z_r - z_b) / z_b``, world units at the
receiver, with ``size = sqrt(area)`` (the side of the square of the light's area).

Depth test. A tap reads the depth ``d`` of a texel, sampled along the ray through its centre plus
the map's jitter; the receiver counts as lit by that tap where ``d >= z_p - bias``, ``z_p`` the
depth of the receiver's tangent plane (its geometric normal) along that same ray, and ``bias`` the
ShadowBias's ``constant`` in texel footprints (``z_p / fx``). A planar receiver thus never shadows
itself at any kernel width (receiver-plane depth bias); where the tap's ray misses the plane in
front, the plain PCSS test against the receiver's depth ``z_r`` is used. A light point behind the
receiver's tangent plane lights nothing (a receiver facing away from the whole light is 0);
background pixels hold 0.

Kernels. ``n_u x n_v`` strata of the light's parameter square (the most nearly square
factorisation of the sample count: 4 x 4 for 16, 8 x 4 for 32), each stratum's centre moved by a
per-pixel toroidal shift from the R2 sequence over a 4 x 4 pixel tile (interleaved sampling: the
16 shifts of a tile together cover the strata evenly; the tile is fixed, so the result does not
flicker); the blocker search uses the shift plus one half.

Temporal light sampling (Scherzer, Schwarzler, Mattausch, Wimmer, ISVC 2009): see
:class:`TemporalSoftShadows`.

Nothing here is differentiable: the tests are binary and computed under ``torch.no_grad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from ..core.camera import halton
from ..core.checks import (
    any_true,
    check_bool,
    check_dtype,
    check_float,
    check_float_dtype,
    check_int,
    check_range,
    check_same_device,
    check_shape,
)
from ..core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectSettings, fetch
from .shadows import DEFAULT_CONSTANT_BIAS, MIN_LIGHT_DEPTH, ShadowMap

__all__ = [
    "RectArea", "PCSSSettings", "PCSSResult", "PCSS_PRESETS", "pcss", "sample_visibility", "moving_region",
    "light_sample", "kernel_uv", "standard_error", "TemporalSoftSettings", "TemporalSoftShadows", "GATES",
]

PCSS_PRESETS = {"PCSS-16": (16, 16), "PCSS-32": (32, 32)}  # (blocker samples, filter samples)
DEFAULT_NEAR_FRACTION = 0.25  # blockers are searched from 0.25 z_r to the receiver: 3 x the light's
#                               width at the receiver's projection (a wider search needs more samples)
TILE = 4  # pixels: the interleaved tile of per-pixel kernel shifts (16 shifts)
R2 = (0.7548776662466927, 0.5698402909980532)  # 1/g, 1/g^2 with g the plastic number: the R2 sequence's steps
GATES = ("error", "never", "always")
DEFAULT_PRIOR_WEIGHT = 1.0  # light samples the PCSS estimate counts as in psi: PCSS from an off-centre light
#                             point errs about as much as one hard sample where blockers overlap; the best of
#                             0.25-4 on cornell's moving block (benchmarks/soft_shadows.py)
DEFAULT_MOVING_HISTORY = 2  # samples the moving region keeps: the best of 0 (restart), 2, 3, 4, 8, 16 there
DEFAULT_MOVING_PCSS = (16, 8)  # blocker, filter samples of the moving region's PCSS prior: the prior is blended
#                                with the region's window of light samples, so half PCSS-16's filter taps cost
#                                less and err little more there (8 blocker taps miss blockers: far worse)
CENTRE_MOVING_PRIOR_WEIGHT = 8.0  # light samples the moving region's PCSS prior counts as when it comes from a
#                                   map of the light's centre (it errs less than a 3-sample window): of 1-32 the
#                                   one no worse than PCSS-16 on the changed pixels of both benchmark scenes
DEFAULT_ERROR_THRESHOLD = 0.05  # standard error above which the filter runs: about 4 % visibility steps
#                                 are what a 8-bit display shows on a mid-grey shadow
DEFAULT_FILTER_SCALE = 0.5  # filter radius per penumbra width (on screen) at one sample: half the penumbra
DEFAULT_MAX_RADIUS = 12.0  # px: the filter's largest radius (its 8 taps spread no further)
FILTER_TAPS = 8  # neighbours per filtered pixel, on a golden-angle spiral rotated every frame
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))  # radians: successive spiral taps never line up
DEFAULT_PLANE_TOLERANCE = 0.25  # neighbours farther than 0.25 x the filter radius from the pixel's tangent
#                                 plane are on another surface
DEFAULT_NORMAL_COS = 0.9  # neighbours whose normal turned by more than ~25 degrees are another surface


# ------------------------------------------------------------------------------------ the light
@dataclass(frozen=True)
class RectArea:
    """A rectangular (parallelogram) area light: ``corner + a edge_u + b edge_v``, ``a, b`` in [0, 1].

    Fields (world units, stored as ``(3,)`` float64 tensors): ``corner``, ``edge_u``, ``edge_v``.
    Zero edges are allowed: a light of zero area is a point light (every kernel collapses to the
    receiver's own texel).
    """

    corner: torch.Tensor
    edge_u: torch.Tensor
    edge_v: torch.Tensor

    def __post_init__(self):
        for name in ("corner", "edge_u", "edge_v"):
            v = torch.as_tensor(getattr(self, name), dtype=torch.float64).detach().cpu().reshape(-1)
            if v.numel() != 3 or not bool(torch.isfinite(v).all()):
                raise SettingsError(f"RectArea.{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def of(cls, light) -> RectArea:
        """The area of any light with ``corner``, ``edge_u``, ``edge_v`` (e.g. ``data_gen.scene.RectLight``)."""
        try:
            return cls(light.corner, light.edge_u, light.edge_v)
        except AttributeError as e:
            raise DTypeError(f"RectArea.of: expected a light with corner, edge_u, edge_v, got {type(light).__name__}") \
                from e

    @property
    def area(self) -> float:
        """World units squared."""
        return float(torch.linalg.vector_norm(torch.linalg.cross(self.edge_u, self.edge_v)))

    @property
    def size(self) -> float:
        """``sqrt(area)``, world units: the side of the square of the light's area (the penumbra's scale)."""
        return math.sqrt(self.area)

    @property
    def centre(self) -> torch.Tensor:
        """``(3,)`` float64 world position."""
        return self.corner + 0.5 * (self.edge_u + self.edge_v)

    def points(self, uv: torch.Tensor) -> torch.Tensor:
        """World points ``(..., 3)`` float64 for parameters ``uv`` ``(..., 2)`` in [0, 1]^2."""
        uv = torch.as_tensor(uv, dtype=torch.float64)
        return self.corner + uv[..., :1] * self.edge_u + uv[..., 1:2] * self.edge_v


def light_sample(frame: int) -> tuple[float, float]:
    """The light parameters ``(u, v)`` in [0, 1)^2 of frame ``frame``'s shadow map: Halton(2, 3) at ``frame + 1``.

    Low-discrepancy: the first ``n`` frames' points cover the light about as evenly as ``n``
    strata, for every ``n`` (the index skips the corner point ``(0, 0)``).

    >>> light_sample(0)
    (0.5, 0.3333333333333333)
    """
    check_int(frame, "frame", lo=0)
    return halton(frame + 1, 2), halton(frame + 1, 3)


def _grid(count: int) -> tuple[int, int]:
    """``(n_u, n_v)`` with ``n_u * n_v == count``, as nearly square as possible, ``n_u >= n_v``."""
    nv = math.isqrt(count)
    while count % nv:
        nv -= 1
    return count // nv, nv


def kernel_uv(count: int, phase: float = 0.0, dtype=torch.float64) -> torch.Tensor:
    """``(TILE * TILE, count, 2)`` light parameters in [0, 1)^2: strata centres moved by each tile pixel's R2 shift.

    >>> kernel_uv(16).shape
    torch.Size([16, 16, 2])
    """
    nu, nv = _grid(count)
    gu, gv = torch.meshgrid((torch.arange(nu, dtype=dtype) + 0.5) / nu, (torch.arange(nv, dtype=dtype) + 0.5) / nv,
                            indexing="ij")
    base = torch.stack((gu.reshape(-1), gv.reshape(-1)), -1)
    t = torch.arange(TILE * TILE, dtype=dtype)
    shift = torch.stack((torch.frac(phase + t * R2[0]), torch.frac(phase + t * R2[1])), -1)
    # the shift moves by less than one stratum: every stratum keeps exactly one sample
    step = torch.tensor([1.0 / nu, 1.0 / nv], dtype=dtype)
    return torch.frac(base[None] + (shift[:, None] - 0.5) * step)


# ------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class PCSSSettings:
    """Percentage-closer soft shadows (Fernando 2005); the geometry is in the module notes."""

    blocker_samples: int = 16  # taps of the blocker search (PCSS-16)
    filter_samples: int = 16  # taps of the variable-width PCF (PCSS-16: a 4 x 4 grid of light strata)
    near_fraction: float = DEFAULT_NEAR_FRACTION  # the search reaches blockers from near_fraction z_r to z_r
    bias: float = DEFAULT_CONSTANT_BIAS  # texel footprints the receiver-plane depth is lowered by

    def __post_init__(self):
        check_int(self.blocker_samples, "blocker_samples", lo=1)
        check_int(self.filter_samples, "filter_samples", lo=1)
        check_range(self.near_fraction, "near_fraction", 0.0, 1.0, lo_open=True, hi_open=True)
        check_range(self.bias, "bias", lo=0.0)
        if not math.isfinite(float(self.bias)):
            raise SettingsError(f"bias: expected a finite number, got {self.bias}")

    @classmethod
    def preset(cls, name: str, **overrides) -> PCSSSettings:
        """``"PCSS-16"`` (16 + 16 taps) or ``"PCSS-32"`` (32 + 32)."""
        if name not in PCSS_PRESETS:
            raise SettingsError(f"PCSS preset: expected one of {tuple(PCSS_PRESETS)}, got {name!r}")
        b, f = PCSS_PRESETS[name]
        return cls(**{"blocker_samples": b, "filter_samples": f, **overrides})


def _settings(settings) -> PCSSSettings:
    if settings is None:
        return PCSSSettings()
    if isinstance(settings, str):
        return PCSSSettings.preset(settings)
    if not isinstance(settings, PCSSSettings):
        raise DTypeError(f"settings: expected PCSSSettings or a preset name, got {type(settings).__name__}")
    return settings


class PCSSResult(NamedTuple):
    """Result of :func:`pcss` (receivers' dtype; computed pixels only, the rest hold the fill values).

    Fields:
        visibility: ``(B, 1, H, W)`` in [0, 1], 1 lit; 0 at background and back-facing pixels.
        penumbra: ``(B, 1, H, W)`` world units at the receiver, ``size (z_r - z_b) / z_b`` (module
            notes); 0 where the search found no blocker.
        blocker_depth: ``(B, 1, H, W)`` light-view depth of the mean blocker; ``+inf`` where none.
    """

    visibility: torch.Tensor
    penumbra: torch.Tensor
    blocker_depth: torch.Tensor


# -------------------------------------------------------------------------------- receivers
class _Receivers(NamedTuple):
    """The selected receivers of one map, as flat lists of ``N`` points (compute dtype)."""

    index: torch.Tensor  # (N,) flat pixel index b * H * W + i * W + j
    tile: torch.Tensor  # (N,) int64 in [0, 16): the pixel's interleaved kernel shift
    mapb: torch.Tensor  # (N,) int64 the map batch element it is tested against
    proj: torch.Tensor  # (N, 2) image-plane position R_xy / z_r in the light view
    z: torch.Tensor  # (N,) light-view depth
    plane: torch.Tensor  # (N, 4) tangent plane (n_x, n_y, n_z, n . R) in the light view
    front: torch.Tensor  # (N,) bool: the point is in front of the map's eye (z > MIN_LIGHT_DEPTH)


def _inputs(points, normals, hit, mask):
    if isinstance(points, GBuffer):
        gb = points
        if gb.position is None:
            raise ShapeError("pcss: the G-buffer needs its 'position' layer")
        if normals is None:
            normals = gb.geometric_normal if gb.geometric_normal is not None else gb.normal
        points, hit = gb.position, gb.hit if hit is None else hit
    check_float(points, "points")
    d = check_shape(points, ["B", 3, "H", "W"], "points")
    if normals is None:
        raise ShapeError("pcss: the receivers' geometric normals are needed (receiver-plane depth test)")
    check_float(normals, "normals")
    check_shape(normals, [d["B"], 3, d["H"], d["W"]], "normals")
    if hit is None:
        hit = torch.ones(d["B"], 1, d["H"], d["W"], dtype=torch.bool, device=points.device)
    check_dtype(hit, [torch.bool], "hit")
    check_shape(hit, [d["B"], 1, d["H"], d["W"]], "hit")
    sel = hit
    if mask is not None:
        check_dtype(mask, [torch.bool], "mask")
        check_shape(mask, [d["B"], 1, d["H"], d["W"]], "mask")
        sel = hit & mask
    check_same_device(("points", points), ("normals", normals), ("hit", hit), ("mask", mask))
    return points, normals, hit, sel


def _check_map(sm: ShadowMap, b: int, name: str = "shadow_map") -> None:
    if not isinstance(sm, ShadowMap):
        raise DTypeError(f"{name}: expected a ShadowMap, got {type(sm).__name__}")
    if sm.camera.orthographic:
        raise SettingsError(f"{name}: soft shadows need a perspective map from a point on the light")
    if sm.depth.shape[0] not in (1, b):
        raise ShapeError(f"{name}: a map of batch {sm.depth.shape[0]} for {b} receiver frames (expected 1 or {b})")


def _per_receiver(x: torch.Tensor, mapb: torch.Tensor) -> torch.Tensor:
    """Rows of a per-map tensor ``(Bm, ...)`` for each receiver: ``(N, ...)``, or ``(1, ...)`` (broadcasting) if
    ``Bm == 1`` (one map for every receiver: gathering ``N`` copies costs more than the arithmetic on them)."""
    return x if x.shape[0] == 1 else x[mapb]


def _receivers(points, normals, sel, sm: ShadowMap, ct) -> _Receivers:
    b, _, h, w = points.shape
    index = sel.reshape(-1).nonzero().squeeze(1)
    pb = torch.div(index, h * w, rounding_mode="floor")
    rest = index - pb * h * w
    row = torch.div(rest, w, rounding_mode="floor")
    tile = (row % TILE) * TILE + (rest - row * w) % TILE
    mapb = pb if sm.depth.shape[0] == b else torch.zeros_like(pb)
    p = points.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(ct)
    n = normals.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(ct)
    if p.numel() and not (bool(torch.isfinite(p).all()) and bool(torch.isfinite(n).all())):
        raise NonFiniteError("pcss: the receivers' positions or normals have NaN/Inf at hit pixels")
    vfw = sm.camera.view_from_world.to(device=p.device, dtype=ct)  # (Bm, 4, 4)
    if vfw.shape[0] == 1:
        rot, trans = vfw[0, :3, :3], vfw[0, :3, 3]
        pv, nv = p @ rot.T + trans, n @ rot.T
    else:
        rot, trans = vfw[:, :3, :3][mapb], vfw[:, :3, 3][mapb]  # (N, 3, 3), (N, 3)
        # row-wise products: a batched matmul of N tiny matrices costs far more on the CPU
        pv = (rot * p[:, None, :]).sum(-1) + trans
        nv = (rot * n[:, None, :]).sum(-1)
    z = pv[:, 2]
    front = z > MIN_LIGHT_DEPTH
    proj = pv[:, :2] / torch.where(front, z, torch.ones_like(z))[:, None]
    plane = torch.cat((nv, (nv * pv).sum(-1, keepdim=True)), -1)
    return _Receivers(index, tile, mapb, proj, torch.where(front, z, torch.ones_like(z)), plane, front)


def _light_offsets(light: RectArea, sm: ShadowMap, count: int, phase: float, ct, device) -> torch.Tensor:
    """``(Bm, TILE * TILE, count, 2)`` light points relative to the map's eye, light-view x, y (world units)."""
    uv = kernel_uv(count, phase)
    world = light.points(uv).to(device)  # (16, K, 3)
    vfw = sm.camera.view_from_world.to(device)
    view = torch.einsum("bij,tkj->btki", vfw[:, :3, :3], world) + vfw[:, None, None, :3, 3]
    return view[..., :2].to(ct)


def _taps(rec: _Receivers, sm: ShadowMap, offsets: torch.Tensor | None, scale: torch.Tensor | None, bias: float,
          ct) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth tests of ``N`` receivers at ``K`` taps each.

    ``offsets`` ``(Bm, 16, K, 2)`` light points (light-view x, y) and ``scale`` ``(N,)`` the factor ``k``
    that maps them to image-plane offsets (None: the receiver's own texel only, ``K = 1``).
    Returns ``(lit (N, K) bool, depth (N, K) of the texel read, +inf outside the map or behind the eye,
    facing (N, K) bool)``: ``lit`` the depth test alone, ``facing`` whether the tap's light point lies
    in front of the receiver's tangent plane (a light point behind it lights nothing).
    """
    cam = sm.camera
    hs, ws = sm.size
    kmat = _per_receiver(cam.intrinsics.to(device=rec.z.device, dtype=ct), rec.mapb)  # (N or 1, 3, 3)
    fx, fy, cx, cy = kmat[:, 0, 0], kmat[:, 1, 1], kmat[:, 0, 2], kmat[:, 1, 2]
    jit = _per_receiver(cam.jitter.to(device=rec.z.device, dtype=ct).expand(sm.depth.shape[0], 2), rec.mapb)
    pl = rec.plane
    if offsets is None:
        xy = rec.proj[:, None]
        facing = (pl[:, 3:4] < 0)
    else:
        lp = offsets[rec.mapb, rec.tile]  # (N, K, 2)
        xy = rec.proj[:, None] + lp * scale[:, None, None]
        facing = pl[:, None, 0] * lp[..., 0] + pl[:, None, 1] * lp[..., 1] - pl[:, 3:4] > 0
    u = fx[:, None] * xy[..., 0] + cx[:, None] - jit[:, None, 0]
    v = fy[:, None] * xy[..., 1] + cy[:, None] - jit[:, None, 1]
    cu, cv = torch.floor(u), torch.floor(v)
    inside = torch.isfinite(u) & torch.isfinite(v) & (cu >= 0) & (cu < ws) & (cv >= 0) & (cv < hs)
    cu, cv = cu.clamp(0, ws - 1), cv.clamp(0, hs - 1)
    flat = sm.depth.reshape(-1).to(ct)
    d = flat[rec.mapb[:, None] * (hs * ws) + cv.long() * ws + cu.long()]
    d = torch.where(inside & rec.front[:, None], d, torch.full((), math.inf, dtype=ct, device=d.device))
    # the tangent plane's depth along the ray through the texel's sample (centre + jitter)
    sx = (cu + 0.5 + jit[:, None, 0] - cx[:, None]) / fx[:, None]
    sy = (cv + 0.5 + jit[:, None, 1] - cy[:, None]) / fy[:, None]
    den = pl[:, None, 0] * sx + pl[:, None, 1] * sy + pl[:, None, 2]
    num = pl[:, 3:4].expand_as(den)
    zp = num / torch.where(den.abs() > 0, den, torch.ones_like(den))
    # a ray that misses the plane in front stays on the eye's side of it: PCSS's plain test against z_r there
    zp = torch.where((den.abs() > 0) & (zp > 0), zp, rec.z[:, None])
    eps = float(bias) * zp / fx[:, None]
    return d >= zp - eps, d, facing


def _result_image(values: torch.Tensor, index: torch.Tensor, shape, fill: float, dtype) -> torch.Tensor:
    b, h, w = shape
    out = torch.full((b * h * w,), fill, dtype=dtype, device=index.device)
    out[index] = values.to(dtype)
    return out.reshape(b, 1, h, w)


@torch.no_grad()
def _pcss_points(rec: _Receivers, sm: ShadowMap, light: RectArea, s: PCSSSettings, ct):
    """``(visibility, penumbra, blocker depth)`` ``(N,)`` of the receivers (module notes)."""
    dev = rec.z.device
    z = rec.z
    search = _light_offsets(light, sm, s.blocker_samples, 0.5, ct, dev)
    k_search = (1.0 / s.near_fraction - 1.0) / z
    lit, d, _ = _taps(rec, sm, search, k_search, s.bias, ct)
    blocked = ~lit
    count = blocked.sum(1)
    zero = torch.zeros((), dtype=ct, device=dev)
    zb = torch.where(blocked, d, zero).sum(1) / count.clamp_min(1).to(ct)
    some = count > 0
    zb = torch.where(some, zb, torch.full((), math.inf, dtype=ct, device=dev))
    k_filter = torch.where(some, (1.0 / zb.clamp_min(MIN_LIGHT_DEPTH) - 1.0 / z).clamp_min(0.0), zero)
    kernel = _light_offsets(light, sm, s.filter_samples, 0.0, ct, dev)
    lit_f, _, facing = _taps(rec, sm, kernel, k_filter, s.bias, ct)
    # no blocker in reach: every light point in front of the receiver's plane lights it
    vis = ((lit_f | ~some[:, None]) & facing).to(ct).mean(1)
    pen = torch.where(some, light.size * (z - zb).clamp_min(0.0) / zb.clamp_min(MIN_LIGHT_DEPTH), zero)
    return vis, pen, zb


def _prepare(points, normals, hit, mask, shadow_map, light):
    if not isinstance(light, RectArea):
        raise DTypeError(f"light: expected a RectArea (RectArea.of(rect_light)), got {type(light).__name__}")
    pts, nrm, hit, sel = _inputs(points, normals, hit, mask)
    _check_map(shadow_map, pts.shape[0])
    check_same_device(("points", pts), ("shadow_map", shadow_map.depth))
    ct = torch.promote_types(pts.dtype, torch.float32)
    return pts, nrm, hit, sel, ct


def pcss(points, shadow_map: ShadowMap, light: RectArea, settings: PCSSSettings | str | None = None,
         normals: torch.Tensor | None = None, hit: torch.Tensor | None = None,
         mask: torch.Tensor | None = None) -> PCSSResult:
    """Percentage-closer soft shadows of a rectangular light from one shadow map (module notes).

    Args:
        points: ``(B, 3, H, W)`` float world-space receiver points (world units), or a
            :class:`GBuffer` (its ``position``, ``geometric_normal`` (else ``normal``) and ``hit``).
        shadow_map: a perspective :class:`ShadowMap` (batch 1 or ``B``) from a point on the light
            along its normal (usually its centre).
        light: the :class:`RectArea`.
        settings: :class:`PCSSSettings` or a preset name (``"PCSS-16"``, ``"PCSS-32"``); default PCSS-16.
        normals: ``(B, 3, H, W)`` world-space unit geometric normals (needed; overrides the G-buffer's).
        hit: ``(B, 1, H, W)`` bool receiver pixels (default: the G-buffer's, else all).
        mask: optional ``(B, 1, H, W)`` bool: compute only these pixels (the others hold the fill
            values: visibility 0, penumbra 0, blocker depth ``+inf``).
    Returns:
        :class:`PCSSResult` in the receivers' dtype (computed in float32 for half inputs).

    >>> from tctorch import Camera
    >>> cam = Camera.from_fov(90.0, 8, 8, torch.eye(4))
    >>> sm = ShadowMap(torch.full((1, 1, 8, 8), 5.0), cam, "spot")
    >>> light = RectArea((-0.1, -0.1, 0.0), (0.2, 0.0, 0.0), (0.0, 0.2, 0.0))
    >>> p, n = torch.tensor([0.0, 0.0, 5.0]).view(1, 3, 1, 1), torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    >>> pcss(p, sm, light, normals=n).visibility.flatten().tolist()  # the receiver is the map's surface
    [1.0]
    """
    s = _settings(settings)
    pts, nrm, hit, sel, ct = _prepare(points, normals, hit, mask, shadow_map, light)
    b, _, h, w = pts.shape
    rec = _receivers(pts, nrm, sel, shadow_map, ct)
    vis, pen, zb = _pcss_points(rec, shadow_map, light, s, ct)
    dt = pts.dtype
    shape = (b, h, w)
    return PCSSResult(_result_image(vis, rec.index, shape, 0.0, dt), _result_image(pen, rec.index, shape, 0.0, dt),
                      _result_image(zb, rec.index, shape, math.inf, dt))


@torch.no_grad()
def sample_visibility(points, shadow_map: ShadowMap, normals: torch.Tensor | None = None,
                      hit: torch.Tensor | None = None, bias: float = DEFAULT_CONSTANT_BIAS) -> torch.Tensor:
    """Hard shadow of the map's eye (one light point): ``(B, 1, H, W)`` receivers' dtype, 1 lit, 0 shadowed.

    The test of the receiver's own texel with :func:`pcss`'s receiver-plane depth test; outside
    the map lit; background and back-facing pixels 0. Arguments as :func:`pcss`; ``bias`` in
    texel footprints.
    """
    check_range(bias, "bias", lo=0.0)
    pts, nrm, hit, sel = _inputs(points, normals, hit, None)
    _check_map(shadow_map, pts.shape[0])
    ct = torch.promote_types(pts.dtype, torch.float32)
    b, _, h, w = pts.shape
    return _sample_of(_receivers(pts, nrm, sel, shadow_map, ct), shadow_map, bias, (b, h, w), pts.dtype, ct)


def _sample_of(rec: _Receivers, sm: ShadowMap, bias: float, shape, dtype, ct) -> torch.Tensor:
    """:func:`sample_visibility` of receivers already in the map's view (image ``shape`` ``(B, H, W)``, ``dtype``)."""
    lit, _, facing = _taps(rec, sm, None, None, bias, ct)
    return _result_image((lit & facing)[:, 0].to(ct), rec.index, shape, 0.0, dtype)


@torch.no_grad()
def moving_region(points, shadow_map: ShadowMap, light: RectArea, near_fraction: float = DEFAULT_NEAR_FRACTION,
                  normals: torch.Tensor | None = None, hit: torch.Tensor | None = None) -> torch.Tensor:
    """Receivers whose shadow a moving object may change: ``(B, 1, H, W)`` bool.

    True at hit pixels whose blocker region holds a texel of ``shadow_map.dynamic`` (surfaces of
    moving objects): the light scaled by ``k(z_near)`` (module notes), ``z_near`` the larger of
    the nearest moving texel's depth and ``near_fraction z_r`` (no moving blocker is nearer), as
    its bounding box in texels plus one, counted with a summed-area table (four reads per pixel).
    Receivers nearer the light than every moving texel are never in it. All False without a
    ``dynamic`` mask. Arguments as :func:`pcss`.
    """
    check_range(near_fraction, "near_fraction", 0.0, 1.0, lo_open=True, hi_open=True)
    pts, nrm, hit, sel, ct = _prepare(points, normals, hit, None, shadow_map, light)
    b, _, h, w = pts.shape
    if shadow_map.dynamic is None:
        return torch.zeros_like(hit)
    return _moving_of(_receivers(pts, nrm, sel, shadow_map, ct), shadow_map, light, near_fraction, (b, h, w), ct)


def _moving_of(rec: _Receivers, shadow_map: ShadowMap, light: RectArea, near_fraction: float, shape,
               ct) -> torch.Tensor:
    """:func:`moving_region` of receivers already in the map's view (``shadow_map.dynamic`` given): ``(B, 1, H, W)``."""
    b, h, w = shape
    hs, ws = shadow_map.size
    sat = torch.nn.functional.pad(shadow_map.dynamic[:, 0].to(torch.int64).cumsum(1).cumsum(2), (1, 0, 1, 0))
    vfw = shadow_map.camera.view_from_world.to(rec.z.device)
    cs = light.points(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64))
    cv = torch.einsum("bij,kj->bki", vfw[:, :3, :3], cs.to(rec.z.device)) + vfw[:, None, :3, 3]
    reach = _per_receiver(cv[..., :2].abs().amax(1).to(ct), rec.mapb)  # (N or 1, 2) light half-extent, world
    kmat = _per_receiver(shadow_map.camera.intrinsics.to(device=rec.z.device, dtype=ct), rec.mapb)
    fx, fy, cx, cy = kmat[:, 0, 0], kmat[:, 1, 1], kmat[:, 0, 2], kmat[:, 1, 2]
    # a moving blocker lies at or beyond the nearest moving texel's depth: the light scaled by k at that depth
    # bounds where it can be (none nearer than the search reaches either)
    dyn_depth = torch.where(shadow_map.dynamic, shadow_map.depth, torch.full((), math.inf, dtype=shadow_map.depth.dtype,
                                                                             device=shadow_map.depth.device))
    z_dyn = _per_receiver(dyn_depth.reshape(dyn_depth.shape[0], -1).amin(1).to(device=rec.z.device, dtype=ct),
                          rec.mapb)
    z_near = torch.maximum(z_dyn, near_fraction * rec.z)
    k = (1.0 / z_near - 1.0 / rec.z).clamp_min(0.0)
    u = fx * rec.proj[:, 0] + cx
    v = fy * rec.proj[:, 1] + cy
    ru, rv = fx * reach[:, 0] * k + 1.0, fy * reach[:, 1] * k + 1.0  # +1 texel: the jitter and the texel's extent
    finite = torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(ru) & torch.isfinite(rv)
    u, v = torch.where(finite, u, 0.0), torch.where(finite, v, 0.0)
    u0 = (u - ru).floor().clamp(0, ws).long()
    u1 = (u + ru).floor().clamp(-1, ws - 1).long() + 1
    v0 = (v - rv).floor().clamp(0, hs).long()
    v1 = (v + rv).floor().clamp(-1, hs - 1).long() + 1
    flat = sat.reshape(-1)
    stride, base = ws + 1, rec.mapb * (hs + 1) * (ws + 1)
    u1, v1 = torch.maximum(u1, u0), torch.maximum(v1, v0)
    n = flat[base + v1 * stride + u1] - flat[base + v0 * stride + u1] - flat[base + v1 * stride + u0] \
        + flat[base + v0 * stride + u0]
    hitmask = (n > 0) & finite & rec.front & (z_dyn <= rec.z)
    out = torch.zeros(b * h * w, dtype=torch.bool, device=rec.index.device)
    out[rec.index] = hitmask
    return out.reshape(b, 1, h, w)


# ---------------------------------------------------------------------------- temporal soft shadows
@dataclass(frozen=True)
class TemporalSoftSettings:
    """Temporal soft shadows by light sampling (Scherzer et al. 2009); the steps are in :class:`TemporalSoftShadows`."""

    pcss: PCSSSettings = field(default_factory=PCSSSettings)  # the disocclusion and moving-object estimate
    #                                                           (PCSS-16: the paper's fixed 4 x 4 kernel)
    prior_weight: float = DEFAULT_PRIOR_WEIGHT  # light samples the PCSS estimate counts as in psi
    gate: str = "error"  # "error": filter where the standard error > error_threshold; "never"; "always"
    error_threshold: float = DEFAULT_ERROR_THRESHOLD  # standard error above which the filter runs
    filter_scale: float = DEFAULT_FILTER_SCALE  # filter radius, in penumbra widths on screen, at n = 1
    max_radius: float = DEFAULT_MAX_RADIUS  # px: the filter's largest radius
    plane_tolerance: float = DEFAULT_PLANE_TOLERANCE  # neighbours off the tangent plane by more (x radius) drop
    normal_cos: float = DEFAULT_NORMAL_COS  # neighbours whose normals differ by more drop
    bias: float = DEFAULT_CONSTANT_BIAS  # texel footprints of the per-frame hard test
    invalidate_moving: bool = True  # restart (and fall back to PCSS) where moving objects reach the shadow
    moving_history: int = DEFAULT_MOVING_HISTORY  # samples the moving region keeps (a sliding window, PCSS
    #                                              its new prior); 0: the paper's restart, the output is PCSS
    moving_pcss: PCSSSettings = field(default_factory=lambda: PCSSSettings(*DEFAULT_MOVING_PCSS))  # the moving
    #                                 region's PCSS prior where the pixel keeps a window (moving_history > 0)
    moving_prior_weight: float | None = None  # light samples the moving region's new PCSS prior counts as;
    #                                           None: CENTRE_MOVING_PRIOR_WEIGHT where update is given a centre
    #                                           map, else prior_weight (the off-centre estimate's weight)
    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # the core's cache-miss tests

    def __post_init__(self):
        for name in ("pcss", "moving_pcss"):
            if not isinstance(getattr(self, name), PCSSSettings):
                raise SettingsError(f"{name}: expected PCSSSettings, got {type(getattr(self, name)).__name__}")
        check_range(self.prior_weight, "prior_weight", lo=0.0)
        if self.gate not in GATES:
            raise SettingsError(f"gate: expected one of {GATES}, got {self.gate!r}")
        check_range(self.error_threshold, "error_threshold", lo=0.0)
        check_range(self.filter_scale, "filter_scale", lo=0.0)
        check_range(self.max_radius, "max_radius", lo=0.0)
        check_range(self.plane_tolerance, "plane_tolerance", lo=0.0, lo_open=True)
        check_range(self.normal_cos, "normal_cos", -1.0, 1.0)
        check_range(self.bias, "bias", lo=0.0)
        if self.moving_prior_weight is not None:
            check_range(self.moving_prior_weight, "moving_prior_weight", lo=0.0)
            if not math.isfinite(float(self.moving_prior_weight)):
                raise SettingsError(f"moving_prior_weight: expected a finite number, got {self.moving_prior_weight}")
        for name in ("prior_weight", "error_threshold", "filter_scale", "max_radius", "plane_tolerance", "bias"):
            if not math.isfinite(float(getattr(self, name))):
                raise SettingsError(f"{name}: expected a finite number, got {getattr(self, name)}")
        check_bool(self.invalidate_moving, "invalidate_moving")
        check_int(self.moving_history, "moving_history", lo=0)
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")


def standard_error(psi: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``sqrt(psi (1 - psi) / n)``: the standard error of the mean of ``n`` binary light samples with mean ``psi``.

    ``psi`` and ``count`` broadcastable float tensors (``count >= 1``); the result in their dtype.

    >>> standard_error(torch.tensor([0.5]), torch.tensor([4.0])).tolist()
    [0.25]
    """
    return (psi * (1.0 - psi)).clamp_min(0.0).div(count.clamp_min(1.0)).sqrt()


class TemporalSoftShadows(TemporalTechnique):
    """``update(frame, shadow_map, light[, centre_map])`` -> ``(B, 1, H, W)`` float visibility in [0, 1] (1 lit).

    Per frame (``frame.gbuffer`` needs ``hit``, ``position``, ``geometric_normal`` or ``normal``,
    ``depth`` and what the reprojection tests read; ``frame.camera`` is needed for the filter's
    screen radius; ``shadow_map`` is this frame's map from the light point :func:`light_sample`
    of the frame (its eye; module notes), batch 1 or ``B``; ``light`` the :class:`RectArea`;
    ``centre_map``, optional, a map of this frame's scene from the light's centre (batch 1 or
    ``B``), the source of every PCSS estimate below instead of ``shadow_map``: PCSS from an
    off-centre point of the light errs more than from its centre (its kernel is the light seen
    from one corner), and a renderer that caches maps renders it once while nothing in it moves):

    1. ``s`` = :func:`sample_visibility` of every pixel (the hard shadow of this frame's light point);
    2. the per-pixel state (sum of the hard results, their count ``n``, the PCSS estimate ``p`` and
       its penumbra width) is reprojected through ``frame.taps(settings.reproject)``; then
       ``sum += s``, ``n += 1`` and ``psi = (sum + w p) / (n + w)`` with ``w = prior_weight``: the
       paper's ``(s + sum) / (n + 1)`` with the disocclusion estimate counted as ``w`` samples, so
       the estimate blends into the sampled result as samples accumulate;
    3. disoccluded pixels (cache misses) start over: ``p`` = :func:`pcss` of ``centre_map`` (else
       of this frame's map; ``settings.pcss``, by default PCSS-16, whose filter is the paper's
       fixed 4 x 4 kernel),
       ``sum = s``, ``n = 1``, and this frame shows ``p``;
    4. moving objects: where :func:`moving_region` finds texels of moving objects (the maps'
       ``dynamic`` masks, this frame's and the previous frame's map) in a pixel's blocker search,
       the history is cut to its last ``moving_history`` samples (``sum`` and ``n`` scaled to
       ``n = moving_history``) and ``p`` becomes this frame's PCSS (of ``centre_map`` where given)
       with ``settings.moving_pcss`` (by default 16 blocker + 8 filter taps: a prior blended with
       the window's samples, never shown alone, so fewer filter taps suffice there),
       counting as ``moving_prior_weight`` samples there this frame, so the shadow follows the
       object with a window of ``moving_history + 1`` samples and the PCSS prior;
       ``moving_history=0`` is the paper's fallback: the pixel restarts as in 3 and shows PCSS
       (PCSS from an off-centre light point errs more than from the centre, which the window
       makes up for). Skipped for a frame made with ``scene_static=True`` and with
       ``invalidate_moving=False``;
    5. the gate: where the standard error ``sqrt(psi (1 - psi) / n)`` (:func:`standard_error`; the
       error of the mean of ``n`` binary samples, the choice the digest names) exceeds
       ``error_threshold`` (``gate="error"``; ``"always"``: every hit pixel, ``"never"``: none),
       the output is a depth- and normal-aware spatial filter of ``psi``: ``FILTER_TAPS`` neighbours
       on a golden-angle spiral (rotated every frame) of radius
       ``min(max_radius, filter_scale * penumbra_px / sqrt(n))``, the penumbra width projected to
       the screen, so the radius follows the penumbra and shrinks as samples accumulate; a
       neighbour weighs its count ``n_q`` and counts only if it lies within ``plane_tolerance *
       radius`` (world) of the pixel's tangent plane and its normal within ``acos(normal_cos)``.
       The filter changes the output only; the state keeps the unfiltered sums.

    Attributes after an update: ``shadow`` (the output), ``psi``, ``count`` (``n``), ``error`` (the
    standard error), ``filtered`` (``(B, 1, H, W)`` bool, where the filter ran), ``fresh``
    (disoccluded), ``restarted`` (moving-object region), ``valid`` (history used).

    Args:
        settings: :class:`TemporalSoftSettings`, or keyword overrides of its fields.
        dtype, device: of the state and output (default: those of the G-buffer's positions).
    """

    settings_class = TemporalSoftSettings

    def __init__(self, settings: TemporalSoftSettings | None = None, *, dtype: torch.dtype | None = None,
                 device=None, **overrides):
        super().__init__(settings, **overrides)
        self.dtype = check_float_dtype(dtype)
        self.device = None if device is None else torch.device(device)
        self._memo_key = ("temporal_soft_shadows.map", id(self))
        self._reset_history()

    def _reset_history(self) -> None:
        self._state: torch.Tensor | None = None  # (B, 4, H, W): sum, n, PCSS estimate, penumbra (world)
        self.shadow = self.psi = self.count = self.error = None
        self.filtered = self.fresh = self.restarted = self.valid = None

    def _check_inputs(self, frame: Frame, shadow_map: ShadowMap, light: RectArea,
                      centre_map: ShadowMap | None = None) -> None:
        if not isinstance(shadow_map, ShadowMap):
            raise DTypeError(f"TemporalSoftShadows.update: expected a ShadowMap, got {type(shadow_map).__name__}")
        _check_map(shadow_map, frame.shape[0])
        if centre_map is not None:
            if not isinstance(centre_map, ShadowMap):
                raise DTypeError(f"TemporalSoftShadows.update: centre_map: expected a ShadowMap or None, got "
                                 f"{type(centre_map).__name__}")
            _check_map(centre_map, frame.shape[0], "centre_map")
            check_same_device(("shadow_map", shadow_map.depth), ("centre_map", centre_map.depth))
        if not isinstance(light, RectArea):
            raise DTypeError(f"TemporalSoftShadows.update: expected a RectArea, got {type(light).__name__}")
        gb = frame.gbuffer
        if gb.position is None or (gb.geometric_normal is None and gb.normal is None):
            raise ShapeError("TemporalSoftShadows.update: the G-buffer needs 'position' and a normal layer")
        if self.settings.gate != "never" and (frame.camera is None or gb.depth is None):
            raise ShapeError("TemporalSoftShadows.update: the filter needs the frame's camera and 'depth' layer")

    @torch.no_grad()
    def _step(self, frame: Frame, previous: Frame | None, shadow_map: ShadowMap, light: RectArea,
              centre_map: ShadowMap | None = None) -> torch.Tensor:
        s = self.settings
        gb = frame.gbuffer
        nrm = gb.geometric_normal if gb.geometric_normal is not None else gb.normal
        hit = gb.hit
        dtype = self.dtype or gb.position.dtype
        device = self.device or gb.position.device
        ct = torch.promote_types(dtype, torch.float32)
        b, h, w = frame.shape
        pts, nrm, _, sel = _inputs(gb.position, nrm, hit, None)
        rct = torch.promote_types(pts.dtype, torch.float32)
        rec = _receivers(pts, nrm, sel, shadow_map, rct)  # this frame's map: its hard test and moving region
        sample = _sample_of(rec, shadow_map, s.bias, (b, h, w), pts.dtype, rct).to(dtype=ct, device=device)
        hit = hit.to(device)
        zero = torch.zeros((), dtype=ct, device=device)
        valid = torch.zeros_like(hit)
        restart = torch.zeros_like(hit)
        if previous is not None and self._state is not None:
            taps = frame.taps(s.reproject)
            valid = taps.valid.to(device) & hit
            old = fetch(self._state, taps)
            if s.invalidate_moving and frame.scene_static is not True:
                if shadow_map.dynamic is not None:
                    restart = _moving_of(rec, shadow_map, light, s.pcss.near_fraction, (b, h, w), rct).to(device)
                prev_map = previous.recall(self._memo_key)
                if prev_map is not None and prev_map.depth.shape[0] in (1, b):
                    restart |= moving_region(gb.position, prev_map, light, s.pcss.near_fraction, nrm,
                                             gb.hit).to(device)
                restart &= hit
        else:
            old = torch.zeros(b, 4, h, w, dtype=ct, device=device)
        cap = float(s.moving_history)
        if cap > 0:
            # the moving region keeps its last `cap` samples' mean (a sliding window) and a new PCSS prior
            n_old = old[:, 1:2]
            shrink = torch.where(restart & valid & (n_old > cap), cap / n_old.clamp_min(1.0), torch.ones_like(n_old))
            old = torch.cat((old[:, 0:1] * shrink, n_old * shrink, old[:, 2:]), 1)
            keep = valid
            fallback = hit & restart & valid
        else:
            keep = valid & ~restart
            fallback = torch.zeros_like(hit)
        start = hit & ~keep
        est = torch.zeros(b, 1, h, w, dtype=ct, device=device)
        pen = torch.zeros_like(est)
        source = shadow_map if centre_map is None else centre_map
        for part, ps in ((start, s.pcss), (fallback, s.moving_pcss)):
            if any_true(part):
                res = pcss(gb.position, source, light, ps, nrm, gb.hit, part)
                est = torch.where(part, res.visibility.to(dtype=ct, device=device), est)
                pen = torch.where(part, res.penumbra.to(dtype=ct, device=device), pen)
        total = torch.where(keep, old[:, 0:1] + sample, sample)
        count = torch.where(keep, old[:, 1:2] + 1.0, torch.ones_like(sample))
        prior = torch.where(keep & ~fallback, old[:, 2:3], est)
        penumbra = torch.where(keep & ~fallback, old[:, 3:4], pen)
        wp = float(s.prior_weight)
        wm = s.moving_prior_weight
        if wm is None:
            wm = wp if centre_map is None else CENTRE_MOVING_PRIOR_WEIGHT
        if wm != wp and any_true(fallback):
            wp = torch.where(fallback, float(wm), wp).to(ct)
        psi = ((total + wp * prior) / (count + wp)).clamp(0.0, 1.0)
        err = standard_error(psi, count)
        if s.gate == "always":
            gate = hit.clone()
        elif s.gate == "never":
            gate = torch.zeros_like(hit)
        else:
            gate = hit & (err > s.error_threshold)
        out = psi
        if any_true(gate):
            out = torch.where(gate, self._filter(frame, psi, count, penumbra, gate, ct, device), psi)
        out = torch.where(start, est, out)
        out = torch.where(hit, out, zero)
        self._state = torch.cat((torch.where(hit, total, zero), torch.where(hit, count, zero),
                                 torch.where(hit, prior, zero), torch.where(hit, penumbra, zero)), 1)
        frame.remember(self._memo_key, shadow_map)
        self.shadow = out.to(dtype)
        self.psi, self.count, self.error = psi.to(dtype), count.to(dtype), err.to(dtype)
        self.filtered, self.fresh, self.restarted, self.valid = gate, hit & ~valid, restart, valid
        return self.shadow

    def _filter(self, frame: Frame, psi, count, penumbra, gate, ct, device) -> torch.Tensor:
        """The depth- and normal-aware filter of ``psi`` at the gated pixels (class notes, step 5)."""
        s = self.settings
        gb = frame.gbuffer
        b, h, w = frame.shape
        cam = frame.camera
        index = gate.reshape(-1).nonzero().squeeze(1)
        pb = torch.div(index, h * w, rounding_mode="floor")
        rest = index - pb * h * w
        row = torch.div(rest, w, rounding_mode="floor")
        col = rest - row * w
        fx = cam.intrinsics.to(device=device, dtype=ct)[:, 0, 0].expand(b)[pb]
        depth = gb.depth.to(device=device, dtype=ct).reshape(-1)[index]
        n = count.reshape(-1)[index]
        pen_px = penumbra.reshape(-1)[index] * fx / depth.clamp_min(MIN_LIGHT_DEPTH)
        radius = (s.filter_scale * pen_px / n.sqrt()).clamp(max=s.max_radius)
        radius = torch.where(torch.isfinite(radius), radius, torch.zeros((), dtype=ct, device=device))
        pos = gb.position.to(device=device, dtype=ct).permute(0, 2, 3, 1).reshape(-1, 3)
        nrm_l = gb.geometric_normal if gb.geometric_normal is not None else gb.normal
        nrm = nrm_l.to(device=device, dtype=ct).permute(0, 2, 3, 1).reshape(-1, 3)
        hitf = gb.hit.to(device).reshape(-1)
        p0, n0 = pos[index], nrm[index]
        v_flat, c_flat = psi.reshape(-1), count.reshape(-1)
        world_r = radius * depth / fx  # world units of the radius at the pixel
        tol = s.plane_tolerance * world_r
        t = torch.arange(FILTER_TAPS, dtype=ct, device=device)
        ang = GOLDEN_ANGLE * (frame.index + t)
        rr = ((t + 0.5) / FILTER_TAPS).sqrt()
        qx = (col.to(ct)[:, None] + 0.5 + radius[:, None] * (rr * torch.cos(ang))).floor().long()
        qy = (row.to(ct)[:, None] + 0.5 + radius[:, None] * (rr * torch.sin(ang))).floor().long()
        ok = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
        q = pb[:, None] * h * w + qy.clamp(0, h - 1) * w + qx.clamp(0, w - 1)  # (M, FILTER_TAPS)
        ok &= hitf[q] & (q != index[:, None])
        ok &= ((pos[q] - p0[:, None]) * n0[:, None]).sum(-1).abs() <= tol[:, None]
        ok &= (nrm[q] * n0[:, None]).sum(-1) >= s.normal_cos
        wq = torch.where(ok, c_flat[q], torch.zeros((), dtype=ct, device=device))
        acc = v_flat[index] * n + (wq * v_flat[q]).sum(1)
        wsum = n + wq.sum(1)
        out = psi.reshape(-1).clone()
        out[index] = acc / wsum
        return out.reshape(b, 1, h, w)
