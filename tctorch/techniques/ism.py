"""Imperfect shadow maps (Ritschel et al. 2008) and their temporally coherent form (Knecht et al.).

One-bounce diffuse indirect light from virtual point lights (VPLs). Each VPL is a cosine-emitting
point light on a directly lit surface; its visibility comes from a tiny paraboloid depth map
splatted from its own subset of a sparse point sampling of the scene, the holes of which are
filled by pull-push. All maps form one atlas ``(N, S, S)``.

API summary (point sets ``(..., 3)`` world units; images ``(B, C, H, W)``):

* :class:`VPLs` (position, normal, flux, key) and :class:`ScenePoints` (position, normal, area):
  plain tensor containers; ``data_gen.vpl`` makes them from a scene with Embree.
* :func:`paraboloid_project` / :func:`paraboloid_unproject`: the map's projection and its inverse.
* :func:`splat_atlas` (scatter-min of the points into the atlas), :func:`pull_push` (hole
  filling), :func:`build_ism` (both) -> :class:`ISMAtlas`.
* :func:`vpl_geometry`: the unshadowed VPL term of every (pixel, VPL) pair (shared with the
  ray-traced reference, which multiplies it by exact visibility instead).
* :func:`indirect` -> ``(B, 3, H, W)`` one-bounce indirect irradiance, VPLs and pixels in chunks.
* :class:`TemporalISM` on the frame protocol: ``update(frame, estimate)`` reuses the previous
  result with Knecht's confidence (position, normal and illumination change).

    vpls, points = sampler.vpls(t), sampler.points(t)       # data_gen.vpl.VPLSampler
    ism = build_ism(vpls, points, ISMSettings(size=32))
    e = indirect(gbuffer, vpls, ism)                          # (B, 3, H, W) W/m^2
    smooth = temporal.update(stream.next(gbuffer, camera), e)

Units: VPL flux in watts per colour channel (``light power x albedo / N``). The result is
irradiance ``E`` (W/m^2 per channel) at each pixel's surface; its outgoing diffuse radiance is
``albedo / pi * E``. Per VPL ``l`` and pixel ``x`` at distance ``r``:
``E += flux_l max(0, cos_l) max(0, cos_x) V / (pi max(r^2, min_distance^2))``. The clamp of
``1/r^2`` (``min_distance``, world units) bounds the VPL singularity: a VPL on the very surface
being shaded gives a finite (zero-cosine) result, and the energy of pairs closer than
``min_distance`` is underestimated (the usual VPL bias; the ray-traced reference
``data_gen.reference_indirect.path_traced_indirect`` has none).

Paraboloid convention: a VPL with normal ``n`` and tangents ``(t1, t2)`` (``orthonormal_basis``)
maps the unit direction ``v = R (P - L) / |P - L|``, ``R = [t1; t2; n]``, to
``uv = v.xy / (1 + v.z)`` in the unit disk (``v.z >= 0``: the hemisphere the VPL emits into;
points behind it are culled). Depth is ``|P - L| / z_far``. Texel ``(i, j)`` of an ``S x S`` map
covers ``uv`` in ``[-1 + 2 j / S, -1 + 2 (j + 1) / S) x [-1 + 2 i / S, ...)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..core.camera import orthonormal_basis
from ..core.checks import (
    check_bool,
    check_finite,
    check_finite_sample,
    check_float,
    check_int,
    check_range,
    check_same_device,
    check_shape,
)
from ..core.errors import NonFiniteError, SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectSettings, fetch

__all__ = [
    "VPLs", "ScenePoints", "ISMSettings", "ISMAtlas", "TemporalISMSettings", "TemporalISM",
    "paraboloid_basis", "paraboloid_project", "paraboloid_unproject", "point_subsets", "splat_atlas",
    "pull_push", "build_ism", "vpl_geometry", "surface_points", "indirect", "knecht_confidence",
    "DEFAULT_ISM_SIZE", "DEFAULT_POINTS_PER_VPL", "DEFAULT_DEPTH_BIAS", "DEFAULT_SLOPE_BIAS", "MAX_SLOPE",
    "DEFAULT_MIN_DISTANCE",
    "DEFAULT_PULL_INTERVAL", "DEFAULT_CHUNK_PAIRS", "MIN_HEMISPHERE_Z", "TINY_DISTANCE", "Z_FAR_MARGIN",
    "DEFAULT_POSITION_WEIGHT", "DEFAULT_NORMAL_WEIGHT", "DEFAULT_ILLUMINATION_WEIGHT", "DEFAULT_MAX_CONFIDENCE",
    "ILLUMINATION_FLOOR",
]

DEFAULT_ISM_SIZE = 32  # texels per map side: between the 16 and 64 of Ritschel et al.'s atlases
DEFAULT_POINTS_PER_VPL = 1024  # points splatted per map: about one per texel of a 32^2 map's disk (pi/4 of it)
DEFAULT_DEPTH_BIAS = 0.02  # relative depth offset of the visibility test: pull-push's averaging error
DEFAULT_SLOPE_BIAS = 1.0  # texel depth spans: a receiver's own splats lie within one span of it
MAX_SLOPE = 10.0  # tan theta_x cap of the slope bias (theta_x ~ 84 degrees): grazing receivers get little light anyway
DEFAULT_MIN_DISTANCE = 0.1  # world units: the 1/r^2 clamp (a tenth of a Cornell box's half width)
DEFAULT_PULL_INTERVAL = 0.05  # fraction of z_far: children within this of the nearest form the front-most layer
DEFAULT_CHUNK_PAIRS = 1 << 20  # (pixel, VPL) pairs per step of indirect(): ~100 MB of float32 temporaries
MIN_HEMISPHERE_Z = 1e-3  # v.z at or below this is the VPL's own tangent plane (its own surface): not splatted
TINY_DISTANCE = 1e-12  # world units: a point at the VPL itself has no direction; its cosines are taken as 0
Z_FAR_MARGIN = 1.01  # z_far = this x the largest VPL-to-point distance: every splatted depth stays below 1
DEFAULT_POSITION_WEIGHT = 0.0  # 1/world units: off. The surface point's own motion (moving objects) says little
#                               about how its indirect light changed; rejecting it made moving objects flicker.
#                               Chosen with the other defaults by benchmarks/ism_sweep.py (one set for all scenes)
DEFAULT_NORMAL_WEIGHT = 4.0  # a normal turned by acos(0.75) ~ 41 degrees gets no confidence
DEFAULT_ILLUMINATION_WEIGHT = 0.0  # off: with a fresh VPL set each frame the estimate's own VPL noise changes the
#                                   luminance by as much as a real change does, so the term mostly threw good
#                                   history away (it limited most pixels' confidence in the sweep)
DEFAULT_MAX_CONFIDENCE = 0.8  # c_B: the history's largest weight (an exponential average of ~5 frames); a longer
#                              history lags behind a moving light
ILLUMINATION_FLOOR = 1e-6  # W/m^2: luminance below which the relative illumination change is taken as 0


# ------------------------------------------------------------------------------------ containers
@dataclass(frozen=True)
class VPLs:
    """``N`` virtual point lights (cosine emitters on lit surfaces).

    Fields:
        position: ``(N, 3)`` float, world units.
        normal: ``(N, 3)`` float, unit, world space: the side of the surface the light arrived from.
        flux: ``(N, 3)`` float, watts per colour channel (0 for a dead VPL).
        key: ``(N,)`` int64 >= 0: the VPL's identity (picks its point subset; changes when the VPL is
            re-sampled, stays while it is kept, so a kept VPL keeps its map's points).
    """

    position: torch.Tensor
    normal: torch.Tensor
    flux: torch.Tensor
    key: torch.Tensor

    def __post_init__(self):
        check_float(self.position, "vpls.position")
        n = check_shape(self.position, ["N", 3], "vpls.position")["N"]
        check_shape(self.normal, [n, 3], "vpls.normal")
        check_shape(self.flux, [n, 3], "vpls.flux")
        check_shape(self.key, [n], "vpls.key")
        check_float(self.normal, "vpls.normal")
        check_float(self.flux, "vpls.flux")
        if self.key.dtype != torch.int64:
            raise SettingsError(f"vpls.key: expected int64, got {self.key.dtype}")
        check_same_device(("vpls.position", self.position), ("vpls.normal", self.normal),
                          ("vpls.flux", self.flux), ("vpls.key", self.key))
        for name in ("position", "normal", "flux"):
            check_finite(getattr(self, name), f"vpls.{name}")
        if n and bool((self.key < 0).any()):
            raise SettingsError("vpls.key: expected keys >= 0")

    def __len__(self) -> int:
        return int(self.position.shape[0])


@dataclass(frozen=True)
class ScenePoints:
    """``M`` surface points of the scene at one time (what the maps are splatted from).

    Fields:
        position: ``(M, 3)`` float, world units.
        normal: ``(M, 3)`` float, unit, world space.
        area: ``(M,)`` float, world units^2: the surface each point stands for.
    """

    position: torch.Tensor
    normal: torch.Tensor
    area: torch.Tensor

    def __post_init__(self):
        check_float(self.position, "points.position")
        m = check_shape(self.position, ["M", 3], "points.position")["M"]
        check_shape(self.normal, [m, 3], "points.normal")
        check_shape(self.area, [m], "points.area")
        check_finite(self.position, "points.position")

    def __len__(self) -> int:
        return int(self.position.shape[0])


# -------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ISMSettings:
    """The imperfect shadow maps and the indirect-light gather (Ritschel et al. 2008)."""

    size: int = DEFAULT_ISM_SIZE  # S: texels per map side, a power of two in [16, 64]
    points_per_vpl: int = DEFAULT_POINTS_PER_VPL  # points splatted into each VPL's map (fewer if the set is smaller)
    depth_bias: float = DEFAULT_DEPTH_BIAS  # relative: lit where |x - L| <= map depth x (1 + bias + slope term)
    slope_bias: float = DEFAULT_SLOPE_BIAS  # multiples of a texel's depth span on the receiver (tan theta_x 4 / S)
    min_distance: float = DEFAULT_MIN_DISTANCE  # world units: 1/r^2 is clamped to 1/min_distance^2
    pull_interval: float = DEFAULT_PULL_INTERVAL  # fraction of z_far: pull's front-most depth interval
    pull_push: bool = True  # fill the maps' holes (False: the raw splats, for comparison)
    chunk_pairs: int = DEFAULT_CHUNK_PAIRS  # (pixel, VPL) pairs per step: bounds the gather's memory
    z_far: float | None = None  # world units of depth 1 (None: from the VPLs' and points' extent)

    def __post_init__(self):
        check_int(self.size, "size", 16, 64)
        if self.size & (self.size - 1):
            raise SettingsError(f"size: expected a power of two in [16, 64], got {self.size}")
        check_int(self.points_per_vpl, "points_per_vpl", 1)
        check_range(self.depth_bias, "depth_bias", 0.0)
        check_range(self.slope_bias, "slope_bias", 0.0)
        check_range(self.min_distance, "min_distance", 0.0, lo_open=True)
        check_range(self.pull_interval, "pull_interval", 0.0)
        check_bool(self.pull_push, "pull_push")
        check_int(self.chunk_pairs, "chunk_pairs", 1)
        if self.z_far is not None:
            check_range(self.z_far, "z_far", 0.0, lo_open=True)
            if not math.isfinite(self.z_far):
                raise SettingsError(f"z_far: expected a finite distance, got {self.z_far}")


@dataclass(frozen=True)
class ISMAtlas:
    """The atlas of one frame's maps.

    Fields:
        depth: ``(N, S, S)`` float, depth / z_far in [0, 1]; ``+inf`` where no point landed and
            pull-push found nothing (an empty map, or ``pull_push=False``).
        z_far: world units of depth 1.
        settings: the :class:`ISMSettings` it was built with (``indirect`` reads its bias and clamp).
    """

    depth: torch.Tensor
    z_far: float
    settings: ISMSettings


# ------------------------------------------------------------------------------------ paraboloid
def paraboloid_basis(normal: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 3)`` rotations ``R = [t1; t2; n]`` (rows) taking world directions to the VPL's frame."""
    t1, t2 = orthonormal_basis(normal)
    return torch.stack((t1, t2, normal), dim=-2)


def paraboloid_project(direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit directions in a VPL's frame ``(..., 3)`` -> map coordinates ``(..., 2)`` and a front mask.

    ``uv = v.xy / (1 + v.z)``: the unit disk for ``v.z >= 0``; ``front`` is ``v.z > MIN_HEMISPHERE_Z``
    (bool ``(...)``). Behind the hemisphere ``uv`` is still finite (the denominator is clamped) but
    meaningless.

    >>> uv, front = paraboloid_project(torch.tensor([[0.0, 0.0, 1.0]]))
    >>> uv.tolist(), front.tolist()
    ([[0.0, 0.0]], [True])
    """
    z = direction[..., 2:3]
    uv = direction[..., :2] / (1.0 + z).clamp_min(MIN_HEMISPHERE_Z)
    return uv, direction[..., 2] > MIN_HEMISPHERE_Z


def paraboloid_unproject(uv: torch.Tensor) -> torch.Tensor:
    """Map coordinates ``(..., 2)`` in the unit disk -> unit directions ``(..., 3)`` in the VPL's frame.

    The inverse of :func:`paraboloid_project`: with ``s = |uv|^2``, ``v.z = (1 - s) / (1 + s)`` and
    ``v.xy = uv (1 + v.z)``.
    """
    s = (uv * uv).sum(-1, keepdim=True)
    z = (1.0 - s) / (1.0 + s)
    return torch.cat((uv * (1.0 + z), z), dim=-1)


def _texel(uv: torch.Tensor, size: int) -> torch.Tensor:
    """Flat texel index ``i * S + j`` (int64) of map coordinates ``(..., 2)``."""
    ij = ((uv * 0.5 + 0.5) * size).floor().clamp(0, size - 1).to(torch.int64)
    return ij[..., 1] * size + ij[..., 0]


# ------------------------------------------------------------------------------------ the atlas
def point_subsets(keys: torch.Tensor, count: int, per_vpl: int) -> torch.Tensor:
    """``(N, K)`` int64 indices into ``count`` points: VPL ``key`` takes the block
    ``key * K .. key * K + K - 1`` (mod ``count``) of the point list, ``K = min(per_vpl, count)``.

    The point list is in random order (``data_gen.vpl`` shuffles it once), so each block is a random
    subset, successive keys get disjoint blocks while ``N K <= count``, and a kept VPL keeps its points.
    """
    k = min(per_vpl, count)
    return (keys[:, None] * k + torch.arange(k, device=keys.device)) % count


def _z_far(vpls: VPLs, points: ScenePoints) -> float:
    lo = torch.minimum(vpls.position.amin(0), points.position.amin(0))
    hi = torch.maximum(vpls.position.amax(0), points.position.amax(0))
    return float(torch.linalg.vector_norm(hi - lo)) * Z_FAR_MARGIN


def splat_atlas(vpls: VPLs, points: ScenePoints, settings: ISMSettings | None = None,
                z_far: float | None = None) -> torch.Tensor:
    """The raw atlas: each VPL's point subset splatted (one texel per point) with a scatter-min.

    Args:
        vpls: ``N`` VPLs; points: ``M`` scene points (same device).
        settings: :class:`ISMSettings` (size, points_per_vpl, chunk_pairs).
        z_far: world units of depth 1 (default ``settings.z_far`` or the extent of VPLs and points).
    Returns:
        ``(N, S, S)`` float (the points' dtype): depth / z_far of the nearest point per texel,
        ``+inf`` where none landed.
    """
    s = settings or ISMSettings()
    n, m, size = len(vpls), len(points), s.size
    dtype, dev = points.position.dtype, points.position.device
    atlas = torch.full((n * size * size,), math.inf, dtype=dtype, device=dev)
    if n == 0 or m == 0:
        return atlas.reshape(n, size, size)
    zf = float(z_far if z_far is not None else (s.z_far or _z_far(vpls, points)))
    k = min(s.points_per_vpl, m)
    rot = paraboloid_basis(vpls.normal.to(dtype))
    step = max(1, s.chunk_pairs // k)
    for a in range(0, n, step):
        z = min(n, a + step)
        idx = point_subsets(vpls.key[a:z], m, s.points_per_vpl)  # (n', K)
        rel = points.position[idx] - vpls.position[a:z, None].to(dtype)  # (n', K, 3)
        dist = torch.linalg.vector_norm(rel, dim=-1)
        v = torch.bmm(rel, rot[a:z].transpose(1, 2)) / dist.clamp_min(TINY_DISTANCE)[..., None]
        uv, front = paraboloid_project(v)
        flat = _texel(uv, size) + (torch.arange(a, z, device=dev) * (size * size))[:, None]
        depth = torch.where(front, dist / zf, torch.full_like(dist, math.inf))  # culled points change nothing
        atlas.scatter_reduce_(0, flat.reshape(-1), depth.reshape(-1), reduce="amin", include_self=True)
    return atlas.reshape(n, size, size)


def pull_push(depth: torch.Tensor, interval: float = DEFAULT_PULL_INTERVAL) -> torch.Tensor:
    """Fill the holes (``+inf`` texels) of ``(N, S, S)`` depth maps (Marroquim et al. 2007).

    Pull: each coarser level averages, per 2x2 block, the written children whose depth lies within
    ``interval`` of the block's nearest child (the front-most layer, so a foreground surface is not
    averaged with the background behind it). Push: from the coarsest level down, every hole of a
    finer level takes the bilinear 9/3/3/1 blend of the written texels among its four nearest
    coarser ones. Written texels keep their values; every hole of a map with at least one written
    texel is filled. ``S`` must be a power of two.

    Args:
        depth: ``(N, S, S)`` float, non-negative depths, ``+inf`` for holes.
        interval: depth units of ``depth``.
    Returns:
        ``(N, S, S)`` float, same dtype; a map with no written texel stays all ``+inf``.
    """
    check_float(depth, "depth")
    d = check_shape(depth, ["N", "S", "S2"], "depth")
    size = d["S"]
    if d["S2"] != size or size & (size - 1):
        raise ShapeError(f"depth: expected square maps with a power-of-two side, got {tuple(depth.shape)}")
    levels = [depth]
    while levels[-1].shape[-1] > 1:
        fine = levels[-1]
        n, s = fine.shape[0], fine.shape[-1] // 2
        kids = fine.reshape(n, s, 2, s, 2).permute(0, 1, 3, 2, 4).reshape(n, s, s, 4)
        near = kids.amin(-1, keepdim=True)
        keep = torch.isfinite(kids) & (kids <= near + interval)
        total = torch.where(keep, kids, torch.zeros_like(kids)).sum(-1)
        cnt = keep.sum(-1)
        levels.append(torch.where(cnt > 0, total / cnt.clamp_min(1), torch.full_like(total, math.inf)))
    filled = levels[-1]
    for fine in reversed(levels[:-1]):
        filled = torch.where(torch.isfinite(fine), fine, _push(filled))
    return filled


def _push(coarse: torch.Tensor) -> torch.Tensor:
    """``(N, s, s)`` -> ``(N, 2s, 2s)``: each fine texel's 9/3/3/1 blend of its 4 nearest coarse
    texels (those written; +inf where none is), edges clamped."""
    n, s = coarse.shape[0], coarse.shape[-1]
    pad = torch.nn.functional.pad(coarse[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    ok = torch.isfinite(pad)
    val = torch.where(ok, pad, torch.zeros_like(pad))
    out = coarse.new_empty(n, 2 * s, 2 * s)
    for a in (0, 1):  # fine row parity: neighbour row above (a = 0) or below (a = 1)
        for b in (0, 1):
            rows = (slice(1, s + 1), slice(2 * a, s + 2 * a))  # own row, neighbour row
            cols = (slice(1, s + 1), slice(2 * b, s + 2 * b))
            num = torch.zeros(n, s, s, dtype=coarse.dtype, device=coarse.device)
            den = torch.zeros_like(num)
            for ri, wr in ((rows[0], 3.0), (rows[1], 1.0)):
                for ci, wc in ((cols[0], 3.0), (cols[1], 1.0)):
                    w = ok[:, ri, ci].to(coarse.dtype) * (wr * wc)
                    num += w * val[:, ri, ci]
                    den += w
            out[:, a::2, b::2] = torch.where(den > 0, num / den.clamp_min(1e-30), torch.full_like(num, math.inf))
    return out


def build_ism(vpls: VPLs, points: ScenePoints, settings: ISMSettings | None = None) -> ISMAtlas:
    """Splat (:func:`splat_atlas`) and fill (:func:`pull_push`) the atlas of ``vpls`` from ``points``."""
    s = settings or ISMSettings()
    if not isinstance(s, ISMSettings):
        raise SettingsError(f"settings: expected ISMSettings, got {type(s).__name__}")
    check_same_device(("vpls.position", vpls.position), ("points.position", points.position))
    zf = s.z_far if s.z_far is not None else (_z_far(vpls, points) if len(vpls) and len(points) else 1.0)
    raw = splat_atlas(vpls, points, s, zf)
    depth = pull_push(raw, s.pull_interval) if s.pull_push else raw
    return ISMAtlas(depth, float(zf), s)


# ------------------------------------------------------------------------------------ the gather
def vpl_geometry(points: torch.Tensor, normals: torch.Tensor, vpls: VPLs, min_distance: float,
                 first: int = 0, last: int | None = None, centre: torch.Tensor | None = None,
                 with_cos: bool = False):
    """The unshadowed term of every (point, VPL) pair, for VPLs ``first .. last - 1``.

    Args:
        points: ``(P, 3)`` float, world units (surface points being shaded).
        normals: ``(P, 3)`` float, unit (the side being shaded, e.g. camera-facing).
        vpls: the VPLs; min_distance: the 1/r^2 clamp, world units.
        centre: optional ``(3,)`` world point subtracted from both sides first (the pairwise terms
            are formed as dot products, whose rounding grows with the coordinates' magnitude).
    Returns:
        ``(g, distance)``, each ``(P, n)`` in the points' dtype: ``g = max(0, cos_l) max(0, cos_x) /
        (pi max(r^2, min_distance^2))`` (1/m^2; multiply by flux and visibility), ``distance = r``;
        with ``with_cos`` also ``max(0, cos_x)`` ``(P, n)``. A VPL at the point itself (``r = 0``) has
        zero cosines: ``g = 0``.

    Every pairwise quantity is a dot product, so it is formed by a ``(P, 3) x (3, n)`` product
    rather than a ``(P, n, 3)`` difference: a few passes over the ``P n`` pairs instead of dozens.
    """
    last = len(vpls) if last is None else last
    dt = points.dtype
    c = points.new_zeros(3) if centre is None else centre.to(dt)
    x = points - c
    lp = vpls.position[first:last].to(dt) - c
    ln = vpls.normal[first:last].to(dt)
    nx = normals.to(dt)
    r2 = ((x * x).sum(-1)[:, None] + (lp * lp).sum(-1)[None]).addmm_(x, lp.T, alpha=-2.0).clamp_min_(0)
    dist = r2.sqrt()
    inv = 1.0 / dist.clamp_min(TINY_DISTANCE)
    cos_l = (x @ ln.T).sub_((lp * ln).sum(-1)[None]).mul_(inv).clamp_min_(0)  # n_l . (x - L) / r
    cos_x = (nx @ lp.T).sub_((nx * x).sum(-1)[:, None]).mul_(inv).clamp_min_(0)  # n_x . (L - x) / r
    g = cos_l.mul_(cos_x if not with_cos else cos_x.clone())
    g.div_(r2.clamp_min_(min_distance * min_distance).mul_(math.pi))
    if with_cos:
        return g, dist, cos_x
    return g, dist


def _ism_visible(x: torch.Tensor, dist: torch.Tensor, cos_x: torch.Tensor, vpls: VPLs, ism: ISMAtlas,
                 first: int, last: int, rot: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``(P, n)`` bool: the ISM's visibility of VPLs ``first .. last - 1`` from points ``x`` ``(P, 3)``.

    Lit where ``r <= depth z_far (1 + depth_bias + slope_bias (4 / S) min(tan theta_x, MAX_SLOPE))``:
    a receiver seen by the VPL at angle ``theta_x`` from its normal spans ``r (4 / S) tan theta_x``
    of depth across one texel (``4 / S`` radians: a texel's angle at the map's centre), so its own
    splats are not taken for occluders.

    The paraboloid coordinates ``v.xy / (1 + v.z)`` of the unit direction ``v = R (x - L) / r`` are
    ``u.xy / (r + u.z)`` of the unnormalised ``u = R (x - L)``, again one product per component.
    """
    s = ism.settings
    dt = x.dtype
    lp = vpls.position[first:last].to(dt) - centre
    xc = x - centre
    r = rot[first:last]  # (n, 3, 3), rows t1, t2, n
    comp = []
    for i in range(3):
        ri = r[:, i]  # (n, 3)
        comp.append((xc @ ri.T).sub_((lp * ri).sum(-1)[None]))
    den = (dist + comp[2]).clamp_min_(TINY_DISTANCE)  # r (1 + v.z) > 0 in front; behind, g is 0 anyway
    half = 0.5 * s.size
    ix = comp[0].div_(den).add_(1.0).mul_(half).floor_().clamp_(0, s.size - 1)
    iy = comp[1].div_(den).add_(1.0).mul_(half).floor_().clamp_(0, s.size - 1)
    base = (torch.arange(first, last, device=x.device, dtype=dt) * (s.size * s.size))[None]
    tex = iy.mul_(s.size).add_(ix).add_(base).to(torch.int64)
    stored = torch.take(ism.depth.to(dt), tex)
    c = cos_x.clamp_min(1.0 / MAX_SLOPE)  # tan = sqrt(1 - c^2) / c, at most ~MAX_SLOPE
    slope = (1.0 - c * c).sqrt_().div_(c).clamp_max_(MAX_SLOPE).mul_(s.slope_bias * 4.0 / s.size)
    return dist <= stored.mul_(ism.z_far).mul_(slope.add_(1.0 + s.depth_bias))


def surface_points(gbuffer: GBuffer) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The hit pixels of a G-buffer as point sets: ``(flat (P,) int64 index into B H W, position (P, 3),
    normal (P, 3))`` in the layers' dtype (world units; unit camera-facing normals).

    Raises :class:`ShapeError` for an empty image or a missing ``position`` / ``normal`` layer and
    :class:`NonFiniteError` for NaN/Inf at a hit pixel.
    """
    if not isinstance(gbuffer, GBuffer):
        raise SettingsError(f"gbuffer: expected a tctorch GBuffer, got {type(gbuffer).__name__}")
    if gbuffer.position is None or gbuffer.normal is None:
        raise ShapeError("gbuffer: the 'position' and 'normal' layers are required")
    b, h, w = gbuffer.shape
    if b * h * w == 0:
        raise ShapeError(f"gbuffer: empty image {(b, h, w)}")
    check_float(gbuffer.position, "gbuffer.position")
    hit = gbuffer.hit.reshape(-1)
    flat = hit.nonzero().squeeze(1)

    def gather(x):
        return x.permute(0, 2, 3, 1).reshape(-1, 3)[flat]

    p, n = gather(gbuffer.position), gather(gbuffer.normal)
    if p.numel() and not (bool(torch.isfinite(p).all()) and bool(torch.isfinite(n).all())):
        raise NonFiniteError("gbuffer: the position or normal layer has NaN/Inf at hit pixels")
    return flat, p, n


def indirect(gbuffer: GBuffer, vpls: VPLs, ism: ISMAtlas | None) -> torch.Tensor:
    """One-bounce diffuse indirect irradiance from ``vpls``, visibility from the ISM atlas.

    Args:
        gbuffer: ``B`` frames; uses ``hit``, ``position`` (world units) and ``normal`` (unit, the
            camera-facing shading normal).
        vpls: ``N`` VPLs (on the G-buffer's device). ``N = 0`` gives zeros.
        ism: the atlas built for ``vpls`` (:func:`build_ism`), or None for no shadowing at all
            (every VPL sees every point: the unshadowed bound, with the default settings' clamp).
    Returns:
        ``(B, 3, H, W)`` float (the position layer's dtype), W/m^2 per channel (module notes for the
        formula and the 1/r^2 clamp); 0 at background pixels. Pixels and VPLs are processed in chunks
        of ``ism.settings.chunk_pairs`` pairs, so memory stays bounded whatever ``B H W N``: the
        temporaries of one chunk (about 120 bytes per pair in float32) plus ``(P, 3)`` arrays of the
        ``P`` hit pixels.

    A hit pixel with NaN/Inf position or normal raises :class:`NonFiniteError`.
    """
    flat, p, n = surface_points(gbuffer)
    b, h, w = gbuffer.shape
    s = ism.settings if ism is not None else ISMSettings()
    dtype, dev = p.dtype, p.device
    nv = len(vpls)
    if ism is not None:
        check_shape(ism.depth, [nv, s.size, s.size], "ism.depth")
    out = torch.zeros(b * h * w, 3, dtype=dtype, device=dev)
    if nv == 0 or len(flat) == 0:
        return out.reshape(b, h, w, 3).permute(0, 3, 1, 2).contiguous()
    check_same_device(("gbuffer.position", p), ("vpls.position", vpls.position))
    flux = vpls.flux.to(dtype)
    rot = paraboloid_basis(vpls.normal.to(dtype)) if ism is not None else None
    centre = vpls.position.to(dtype).mean(0)
    vstep = max(1, min(nv, s.chunk_pairs))
    pstep = max(1, s.chunk_pairs // vstep)
    acc = torch.zeros(len(flat), 3, dtype=dtype, device=dev)
    for a in range(0, nv, vstep):
        z = min(nv, a + vstep)
        for pa in range(0, len(flat), pstep):
            pz = min(len(flat), pa + pstep)
            if ism is None:
                g, dist = vpl_geometry(p[pa:pz], n[pa:pz], vpls, s.min_distance, a, z, centre)
            else:
                g, dist, cos_x = vpl_geometry(p[pa:pz], n[pa:pz], vpls, s.min_distance, a, z, centre, True)
                g.mul_(_ism_visible(p[pa:pz], dist, cos_x, vpls, ism, a, z, rot, centre))
            acc[pa:pz] += g @ flux[a:z]
    out[flat] = acc
    return out.reshape(b, h, w, 3).permute(0, 3, 1, 2).contiguous()


# ------------------------------------------------------------------------------ temporal coherence
@dataclass(frozen=True)
class TemporalISMSettings:
    """Knecht et al.'s temporal coherence: ``conf = saturate(1 - max(e_pos, e_norm, e_ill)) c_B``.

    ``e_pos = w_p |x_t - x_{t-1}|`` (world distance between the pixel's surface point and the
    reprojected previous one: object motion and reprojection error), ``e_norm = w_n (1 - n_t . n_{t-1})``,
    ``e_ill = w_i saturate(rel^3)`` with ``rel = |Y_t - Y_{t-1}| / max(Y_t, Y_{t-1})`` the relative
    change of luminance between this frame's estimate and the reprojected result. Knecht et al. use
    the absolute change; the relative one makes ``w_i`` independent of the light's units. The
    result is ``conf history + (1 - conf) estimate``; misses take the estimate.

    The weights are scene dependent (the paper publishes none). The defaults are one set for every
    scene, chosen by a sweep over a moving light, a moving object and an orbiting camera with moving
    objects (``benchmarks/ism_sweep.py``) against flicker, after-glow and the error to path-traced
    light together: ``w_p = 0`` and ``w_i = 0`` (only the normal term and the reprojection's own
    miss tests reject history) and ``c_B = 0.8``. With a fresh VPL set every frame the estimate's
    VPL noise moves the luminance as much as a real change does, so ``e_ill`` rejected good history
    in most pixels; ``e_pos`` measures a moving object's own displacement, which changes its
    indirect light little. Raise ``w_i`` where the VPLs are kept across frames (the estimate then
    changes only with the scene) and ``w_p`` where objects move far per frame; lower ``c_B`` where
    lights move fast (the history lags behind them), raise it for less flicker.
    """

    position_weight: float = DEFAULT_POSITION_WEIGHT  # w_p, 1/world units
    normal_weight: float = DEFAULT_NORMAL_WEIGHT  # w_n
    illumination_weight: float = DEFAULT_ILLUMINATION_WEIGHT  # w_i
    max_confidence: float = DEFAULT_MAX_CONFIDENCE  # c_B in [0, 1): the history's largest weight
    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # the core's cache-miss tests

    def __post_init__(self):
        check_range(self.position_weight, "position_weight", 0.0)
        check_range(self.normal_weight, "normal_weight", 0.0)
        check_range(self.illumination_weight, "illumination_weight", 0.0)
        check_range(self.max_confidence, "max_confidence", 0.0, 1.0, hi_open=True)
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")


def _luminance(x: torch.Tensor) -> torch.Tensor:
    return 0.2126 * x[:, 0:1] + 0.7152 * x[:, 1:2] + 0.0722 * x[:, 2:3]


def knecht_confidence(position: torch.Tensor, prev_position: torch.Tensor, normal: torch.Tensor,
                      prev_normal: torch.Tensor, estimate: torch.Tensor, history: torch.Tensor,
                      settings: TemporalISMSettings) -> torch.Tensor:
    """``(B, 1, H, W)`` confidence in ``[0, c_B]`` of reusing ``history`` (class notes of the settings).

    Args:
        position, prev_position: ``(B, 3, H, W)`` world units (current, reprojected previous).
        normal, prev_normal: ``(B, 3, H, W)`` unit.
        estimate, history: ``(B, 3, H, W)`` this frame's estimate and the reprojected result (any units).
    """
    s = settings
    e_pos = s.position_weight * torch.linalg.vector_norm(position - prev_position, dim=1, keepdim=True)
    e_norm = s.normal_weight * (1.0 - (normal * prev_normal).sum(1, keepdim=True))
    y, yh = _luminance(estimate), _luminance(history)
    top = torch.maximum(y, yh)
    rel = torch.where(top > ILLUMINATION_FLOOR, (y - yh).abs() / top.clamp_min(ILLUMINATION_FLOOR),
                      torch.zeros_like(top))
    e_ill = s.illumination_weight * (rel ** 3).clamp(0, 1)
    err = torch.maximum(torch.maximum(e_pos, e_norm), e_ill)
    return (1.0 - err).clamp(0, 1) * s.max_confidence


class TemporalISM(TemporalTechnique):
    """``update(frame, estimate)`` -> ``(B, 3, H, W)``: this frame's indirect light blended with the
    reprojected previous result by Knecht's confidence (:class:`TemporalISMSettings`).

    ``estimate`` is this frame's ``(B, 3, H, W)`` float indirect light (e.g. :func:`indirect`; any
    units, finite everywhere); the G-buffer needs ``position`` and ``normal`` (and what the
    reprojection tests read: ``motion``, ``depth``/``prev_depth``, ``object_id``). Misses and the
    first frame return the estimate. Attributes after an update: ``confidence`` ``(B, 1, H, W)``
    (0 at misses).
    """

    settings_class = TemporalISMSettings

    def _reset_history(self) -> None:
        self._result: torch.Tensor | None = None
        self.confidence: torch.Tensor | None = None

    def _check_inputs(self, frame: Frame, estimate: torch.Tensor) -> None:
        gb = frame.gbuffer
        if gb.position is None or gb.normal is None:
            raise SettingsError("TemporalISM: the G-buffer needs its 'position' and 'normal' layers")
        check_float(estimate, "estimate")
        b, h, w = frame.shape
        check_shape(estimate, [b, 3, h, w], "estimate")
        check_finite_sample(estimate, "TemporalISM")

    def _step(self, frame: Frame, previous: Frame | None, estimate: torch.Tensor) -> torch.Tensor:
        taps = frame.taps(self.settings.reproject) if previous is not None else None
        if taps is None or self._result is None:
            self.confidence = torch.zeros_like(estimate[:, :1])
            self._result = estimate
            return estimate
        gb, pg = frame.gbuffer, previous.gbuffer
        dt = estimate.dtype
        hist = fetch(self._result, taps)
        prev_pos = fetch(pg.position.to(dt), taps)
        prev_nrm = fetch(pg.normal.to(dt), taps)
        conf = knecht_confidence(gb.position.to(dt), prev_pos, gb.normal.to(dt), prev_nrm, estimate, hist,
                                 self.settings)
        conf = torch.where(taps.valid, conf, torch.zeros_like(conf))
        out = estimate + conf * (hist - estimate)
        self.confidence = conf
        self._result = out
        return out
