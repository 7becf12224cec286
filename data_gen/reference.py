"""Ground truth by ray casting, as tensors aligned with a G-buffer.

Every function takes a :class:`~data_gen.raycast.Renderer` (its scene, at the given time) and a
:class:`tctorch.GBuffer` of ``B`` frames rendered from that scene, and returns a ``(B, 1, H, W)``
float32 image aligned pixel for pixel with the G-buffer. The rays start at the G-buffer's
surface points (``position``), lifted off the surface along the camera-facing geometric normal
by :func:`data_gen.raycast.offset_ray_origin` (scaled with the scene size), and are traced with
the renderer's threads. Background pixels (``hit`` False) hold 0 in every output.

Estimators and their accuracy:

* :func:`ambient_occlusion` and :func:`area_shadow` are Monte-Carlo estimates of a fraction in
  [0, 1]. They are unbiased (up to the ray offset) and, per pixel, their RMS error is at most
  ``0.5 / sqrt(n)`` for ``n`` rays/samples (the bound for independent samples, reached at a true
  value of 0.5); the stratified patterns used here do better. So 256 rays give a per-pixel error
  below ~0.03, 1024 rays below ~0.016. ``tests/data_gen/test_reference.py`` checks the
  convergence against analytic values and high-ray-count results.
* :func:`area_irradiance` estimates the area integral of a rectangular light (the irradiance per
  unit radiance) from the same stratified samples and rays as :func:`area_shadow`, each weighted
  by its own cosines and inverse squared distance; unbiased, and converging to Lambert's closed
  form for an unoccluded polygon (``tests/data_gen/test_shading_model.py``).
* :func:`hard_shadow` is exact (one ray per pixel).

Sampling: each pixel uses one deterministic stratified pattern (a Fibonacci lattice for AO,
``n x n`` jittered strata for the area light) moved by its own Cranley-Patterson rotation (a
random toroidal shift in [0, 1)^2). A toroidal shift keeps the pattern stratified, so each pixel
gets an unbiased stratified estimate and neighbouring pixels get uncorrelated ones. The shifts
depend only on ``seed`` and the pixel's flat index ``(b, i, j)``, never on chunking or threads,
so results are bit-reproducible. Rays are traced in chunks of at most ``max_rays`` so memory
stays bounded (about 100 bytes per ray in flight) whatever the image size and ray count.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from tctorch import GBuffer
from tctorch.core.camera import orthonormal_basis
from tctorch.core.checks import check_range
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError

from .raycast import Renderer, offset_ray_origin
from .scene import DirectionalLight, PointLight, RectLight, SpotLight

DEFAULT_AO_RAYS = 256  # per-pixel RMS error <= 0.5/sqrt(256) ~ 0.03, typically ~3x less (stratified)
DEFAULT_AREA_SAMPLES = 64  # 8 x 8 strata on the light: error <= 0.5/8 ~ 0.06, typically much less
MAX_RAYS_PER_CHUNK = 1 << 19  # rays in flight per trace call: ~30 MB of ray data, large enough that
#                               per-call overhead (~us) is negligible
LIGHT_TMAX_RELATIVE = 1e-4  # shadow rays stop this fraction short of the light sample, so geometry
#                             at the light itself (an emitter quad, a ceiling) never blocks it
LIGHT_MIN_DISTANCE = 1e-6  # world units: floor of the distance to a light sample in 1/r^2 (a point on
#                            the light itself would get an infinite weight)
TINY_DISTANCE = 1e-300  # float64 guard for a point exactly at a light sample: its direction is 0, so it is unlit
GOLDEN_FRACTION = (math.sqrt(5.0) - 1.0) / 2.0  # 1/phi: the Fibonacci lattice's second coordinate step
NORMAL_MODES = ("geometric", "shading")


# ------------------------------------------------------------------------------------ sampling
def fibonacci_lattice(n: int, dtype=torch.float64) -> torch.Tensor:
    """``(n, 2)`` points in [0, 1)^2: ``((k + 0.5) / n, frac(k / phi))``, a rank-1 lattice.

    Well stratified for any ``n`` (exactly one point per row of an ``n``-row grid).

    >>> fibonacci_lattice(4).shape
    torch.Size([4, 2])
    """
    k = torch.arange(n, dtype=dtype)
    return torch.stack(((k + 0.5) / n, torch.frac(k * GOLDEN_FRACTION)), dim=-1)


def jittered_strata(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """``(n * n, 2)`` points in [0, 1)^2, one uniformly jittered point per cell of an ``n x n`` grid."""
    i = torch.arange(n, dtype=dtype)
    gi, gj = torch.meshgrid(i, i, indexing="ij")
    cells = torch.stack((gi.reshape(-1), gj.reshape(-1)), dim=-1)
    return (cells + torch.rand(n * n, 2, generator=generator, dtype=dtype)) / n


def cosine_hemisphere(u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted unit directions ``(..., 3)`` about +z from ``(..., 2)`` points in [0, 1)^2.

    Malley's method with the area-preserving polar map: ``r = sqrt(u0)``, ``phi = 2 pi u1`` on
    the unit disk, lifted to ``z = sqrt(1 - u0)``; the pdf is ``cos(theta) / pi``, and a
    stratified square pattern stays stratified (a Fibonacci lattice becomes the "spherical
    Fibonacci" cosine pattern).
    """
    r = u[..., 0].sqrt()
    phi = (2.0 * math.pi) * u[..., 1]
    z = (1.0 - u[..., 0]).clamp_min(0.0).sqrt()
    return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), dim=-1)


def pixel_shifts(seed: int, count: int) -> torch.Tensor:
    """``(count, 2)`` float64 Cranley-Patterson shifts in [0, 1)^2, one per flat pixel index."""
    g = torch.Generator().manual_seed(int(seed))
    return torch.rand(count, 2, generator=g, dtype=torch.float64)


# -------------------------------------------------------------------------------------- inputs
def _frame_times(time, b: int) -> list[float]:
    if isinstance(time, torch.Tensor):
        time = time.reshape(-1).tolist()
    if isinstance(time, (int, float)):
        return [float(time)] * b
    times = [float(x) for x in time]
    if len(times) != b:
        raise ShapeError(f"time: expected a number or {b} times (one per G-buffer frame), got {len(times)}")
    return times


def _check_int(value, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < lo:
        raise SettingsError(f"{name}: expected an int >= {lo}, got {value!r}")
    return int(value)


def _surface(gbuffer: GBuffer, need_shading: bool = False):
    """Hit pixels of a G-buffer: flat indices, batch indices, points (float64), normals.

    Returns ``(flat (P,) int64, batch (P,) int64, points (P, 3) float64, geometric (P, 3)
    float32, shading (P, 3) float32 or None)``; normals face the camera.
    """
    if not isinstance(gbuffer, GBuffer):
        raise SettingsError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
    if gbuffer.position is None:
        raise ShapeError("gbuffer: the 'position' layer is required for ray-traced references")
    geo = gbuffer.geometric_normal if gbuffer.geometric_normal is not None else gbuffer.normal
    if geo is None:
        raise ShapeError("gbuffer: a 'geometric_normal' or 'normal' layer is required")
    if need_shading and gbuffer.normal is None:
        raise ShapeError("gbuffer: normal='shading' needs the 'normal' layer")
    b, h, w = gbuffer.shape
    hit = gbuffer.hit.reshape(-1)
    flat = hit.nonzero().squeeze(1)
    batch = torch.div(flat, h * w, rounding_mode="floor")

    def gather(x, dtype):
        return x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])[flat].to(dtype)

    points = gather(gbuffer.position, torch.float64)
    g = gather(geo, torch.float32)
    s = gather(gbuffer.normal, torch.float32) if need_shading else None
    for name, v in (("position", points), ("normal", g)):
        if v.numel() and not bool(torch.isfinite(v).all()):
            raise NonFiniteError(f"gbuffer: the {name} layer has NaN/Inf at hit pixels")
    return flat, batch, points, g, s


def ray_chunks(batch: torch.Tensor, frames: int, per_point: int, max_rays: int):
    """``(frame, start, stop)`` ranges of hit points, at most ``max_rays // per_point`` long.

    ``batch`` is sorted (hit pixels come in flat index order), so each frame's points are one
    contiguous range and every chunk is a slice, never a gather.
    """
    step = max(1, max_rays // max(per_point, 1))
    ends = torch.bincount(batch, minlength=frames).cumsum(0).tolist()
    lo = 0
    for f, hi in enumerate(ends):
        for a in range(lo, hi, step):
            yield f, a, min(hi, a + step)
        lo = hi


def _scatter(flat: torch.Tensor, values: torch.Tensor, shape) -> torch.Tensor:
    b, h, w = shape
    out = torch.zeros(b * h * w, dtype=torch.float32)
    out[flat] = values.to(torch.float32)
    return out.reshape(b, 1, h, w)


# ------------------------------------------------------------------------------ references
def ambient_occlusion(renderer: Renderer, gbuffer: GBuffer, time, rays: int = DEFAULT_AO_RAYS,
                      max_distance: float = math.inf, seed: int = 0, normal: str = "geometric",
                      max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """Ray-traced ambient occlusion: the fraction of cosine-weighted hemisphere rays that are blocked.

    For each hit pixel, ``rays`` directions are drawn cosine-weighted over the hemisphere about
    its normal; a ray counts as blocked if any geometry lies within ``max_distance`` of the
    (offset) surface point. ``AO = blocked / rays``, so **1 means fully occluded** and 0 fully
    open (``1 - AO`` is the usual "ambient visibility" that multiplies ambient light). This is
    the cosine-weighted obscurance of Zhukov et al. with a step falloff at ``max_distance``, the
    quantity GTAO/XeGTAO are tuned against.

    Args:
        renderer: the scene's renderer.
        gbuffer: ``B`` frames rendered from ``renderer.scene``; uses ``hit``, ``position``
            (world units), ``geometric_normal`` (or ``normal`` if absent) and, for
            ``normal="shading"``, ``normal``.
        time: scene time in seconds of the G-buffer (one number, or ``B`` numbers).
        rays: rays per pixel (any int >= 1); per-pixel RMS error <= 0.5/sqrt(rays).
        max_distance: occluders farther than this (world units) are ignored; ``inf`` = any.
        seed: selects the per-pixel pattern rotations (same seed, same result, bit for bit).
        normal: ``"geometric"`` (default) samples the hemisphere of the true (face) surface, so
            no ray enters it; ``"shading"`` samples about the interpolated shading normal (what
            a screen-space method sees in the G-buffer) and counts the rays that point below
            the geometric surface as blocked (the surface itself blocks them).
        max_rays: rays traced per call (memory bound).
    Returns:
        ``(B, 1, H, W)`` float32 in [0, 1]; background pixels 0.
    """
    rays = _check_int(rays, "rays", 1)
    max_rays = _check_int(max_rays, "max_rays", 1)
    check_range(max_distance, "max_distance", lo=0.0, lo_open=True)
    if normal not in NORMAL_MODES:
        raise SettingsError(f"normal: expected one of {NORMAL_MODES}, got {normal!r}")
    shading = normal == "shading"
    flat, batch, points, geo, shade = _surface(gbuffer, need_shading=shading)
    b, h, w = gbuffer.shape
    times = _frame_times(time, b)
    origins = offset_ray_origin(points, geo.to(torch.float64), renderer.scale)
    shifts = pixel_shifts(seed, b * h * w)[flat]
    pattern = fibonacci_lattice(rays)
    axis = shade if shading else geo
    blocked = torch.zeros(len(flat), dtype=torch.int64)
    for f, a, z in ray_chunks(batch, b, rays, max_rays):
        u = torch.frac(pattern[None] + shifts[a:z, None])  # (P, R, 2)
        local = cosine_hemisphere(u.to(torch.float32))
        n = axis[a:z]
        t1, t2 = orthonormal_basis(n)
        d = local[..., :1] * t1[:, None] + local[..., 1:2] * t2[:, None] + local[..., 2:] * n[:, None]
        o = origins[a:z, None].expand(-1, rays, -1)
        occ = renderer.occluded(o.reshape(-1, 3), d.reshape(-1, 3), times[f], max_distance)
        occ = occ.reshape(z - a, rays)
        if shading:
            occ = occ | ((d * geo[a:z, None]).sum(-1) <= 0)
        blocked[a:z] = occ.sum(1)
    return _scatter(flat, blocked.to(torch.float64) / rays, (b, h, w))


def _direction_to_light(light, points: torch.Tensor):
    """Unit directions ``(P, 3)`` float32 toward a point-like light, distances ``(P,)`` (inf if none)."""
    if isinstance(light, DirectionalLight):
        d = -torch.as_tensor(light.direction, dtype=torch.float64).expand_as(points)
        return d.to(torch.float32), torch.full((len(points),), math.inf, dtype=torch.float64)
    v = torch.as_tensor(light.position, dtype=torch.float64) - points
    dist = torch.linalg.norm(v, dim=-1)
    return (v / dist.clamp_min(TINY_DISTANCE)[:, None]).to(torch.float32), dist


def hard_shadow(renderer: Renderer, gbuffer: GBuffer, light, time, cone: bool = True,
                max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """Visibility of a point, spot or directional light: 1 lit, 0 shadowed (one exact ray per pixel).

    A pixel is lit when the segment from its (offset) surface point to the light, stopped
    ``LIGHT_TMAX_RELATIVE`` short of it, meets no geometry (for a directional light: the ray
    toward ``-direction`` escapes the scene). A surface facing away from the light (geometric
    normal . light direction <= 0) is shadowed by itself: 0. With ``cone`` (default), points
    outside a :class:`SpotLight`'s cone get no light: 0. Cosine and distance falloff are
    shading, not visibility, and are not applied.

    Args:
        renderer, gbuffer, time: as :func:`ambient_occlusion`.
        light: a :class:`PointLight`, :class:`SpotLight` or :class:`DirectionalLight` (for a
            :class:`RectLight` use :func:`area_shadow`).
        cone: apply a spot light's cone.
    Returns:
        ``(B, 1, H, W)`` float32, exactly 0 or 1; background pixels 0.
    """
    if isinstance(light, RectLight):
        raise SettingsError("hard_shadow: a RectLight is an area light; use area_shadow")
    if not isinstance(light, (PointLight, SpotLight, DirectionalLight)):
        raise SettingsError(f"hard_shadow: expected a PointLight, SpotLight or DirectionalLight, got "
                            f"{type(light).__name__}")
    max_rays = _check_int(max_rays, "max_rays", 1)
    flat, batch, points, geo, _ = _surface(gbuffer)
    b, h, w = gbuffer.shape
    times = _frame_times(time, b)
    origins = offset_ray_origin(points, geo.to(torch.float64), renderer.scale)
    lit = torch.zeros(len(flat), dtype=torch.bool)
    for f, a, z in ray_chunks(batch, b, 1, max_rays):
        o, g = origins[a:z], geo[a:z]
        d, dist = _direction_to_light(light, o)
        front = (d * g).sum(-1) > 0
        if cone and isinstance(light, SpotLight):
            axis = torch.as_tensor(light.direction, dtype=torch.float32)
            front &= (-d @ axis) >= math.cos(math.radians(light.cone_angle))
        tmax = (dist * (1.0 - LIGHT_TMAX_RELATIVE)).to(torch.float32)
        occ = renderer.occluded(o, d, times[f], tmax)
        lit[a:z] = front & ~occ
    return _scatter(flat, lit, (b, h, w))


def _rect_light_rays(renderer: Renderer, gbuffer: GBuffer, rect_light: RectLight, time, samples: int, seed: int,
                     max_rays: int, need_shading: bool = False):
    """The stratified shadow rays of :func:`area_shadow` and :func:`area_irradiance`, chunk by chunk.

    Checks the arguments, then yields ``(a, z, d, dist, lit, shade)`` per chunk of hit points
    ``[a, z)``: ``d`` ``(P, S, 3)`` float32 unit directions from the offset surface points to
    their ``S = samples`` light points, ``dist`` ``(P, S)`` float64 distances (world units),
    ``lit`` ``(P, S)`` bool (in front of the geometric surface and unoccluded), ``shade`` the
    ``(P, 3)`` float32 shading normals (None without ``need_shading``). The first item yielded is
    ``(flat, shape)``: the hit pixels' flat indices and ``(B, H, W)``.
    """
    if not isinstance(rect_light, RectLight):
        raise SettingsError(f"expected a RectLight, got {type(rect_light).__name__}")
    samples = _check_int(samples, "samples", 1)
    n = math.isqrt(samples)
    if n * n != samples:
        raise SettingsError(f"samples: expected a perfect square (n x n strata), got {samples}")
    max_rays = _check_int(max_rays, "max_rays", 1)
    flat, batch, points, geo, shade = _surface(gbuffer, need_shading=need_shading)
    b, h, w = gbuffer.shape
    yield flat, (b, h, w)
    times = _frame_times(time, b)
    origins = offset_ray_origin(points, geo.to(torch.float64), renderer.scale)
    shifts = pixel_shifts(seed, b * h * w)[flat]
    pattern = jittered_strata(n, torch.Generator().manual_seed(int(seed) ^ 0x5EED))
    corner = torch.as_tensor(rect_light.corner, dtype=torch.float64)
    eu = torch.as_tensor(rect_light.edge_u, dtype=torch.float64)
    ev = torch.as_tensor(rect_light.edge_v, dtype=torch.float64)
    for f, a, z in ray_chunks(batch, b, samples, max_rays):
        uv = torch.frac(pattern[None] + shifts[a:z, None])  # (P, S, 2)
        target = corner + uv[..., :1] * eu + uv[..., 1:] * ev
        v = target - origins[a:z, None]
        dist = torch.linalg.vector_norm(v, dim=-1)
        d = (v / dist.clamp_min(TINY_DISTANCE)[..., None]).to(torch.float32)
        front = (d * geo[a:z, None]).sum(-1) > 0
        o = origins[a:z, None].expand(-1, samples, -1)
        tmax = (dist * (1.0 - LIGHT_TMAX_RELATIVE)).to(torch.float32)
        occ = renderer.occluded(o.reshape(-1, 3), d.reshape(-1, 3), times[f], tmax.reshape(-1))
        yield a, z, d, dist, front & ~occ.reshape(z - a, samples), (shade[a:z] if need_shading else None)


def area_shadow(renderer: Renderer, gbuffer: GBuffer, rect_light: RectLight, time,
                samples: int = DEFAULT_AREA_SAMPLES, seed: int = 0,
                max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """Visible fraction of a rectangular light, by stratified samples on its area.

    The light's parallelogram is split into ``n x n`` strata (``samples = n * n``); each pixel
    casts one shadow ray to one jittered point per stratum (the jittered pattern is shared and
    moved per pixel by a random toroidal shift). A sample is visible when the segment to it,
    stopped ``LIGHT_TMAX_RELATIVE`` short, meets no geometry and it lies in front of the surface
    (geometric normal . direction > 0). The result is the unweighted fraction of the light's
    area that is visible: 1 fully lit, 0 umbra. Emission side and cosine/distance weights are
    shading, not visibility, and are not applied (:func:`area_irradiance` applies them).

    Args:
        renderer, gbuffer, time, seed, max_rays: as :func:`ambient_occlusion`.
        rect_light: the :class:`RectLight`.
        samples: light samples per pixel, a perfect square (16, 64, 256, ...); per-pixel RMS
            error <= 0.5/sqrt(samples).
    Returns:
        ``(B, 1, H, W)`` float32 in [0, 1]; background pixels 0.
    """
    if not isinstance(rect_light, RectLight):
        raise SettingsError(f"area_shadow: expected a RectLight, got {type(rect_light).__name__}")
    rays = _rect_light_rays(renderer, gbuffer, rect_light, time, samples, seed, max_rays)
    flat, shape = next(rays)
    visible = torch.zeros(len(flat), dtype=torch.int64)
    for a, z, _, _, lit, _ in rays:
        visible[a:z] = lit.sum(1)
    return _scatter(flat, visible.to(torch.float64) / samples, shape)


def area_irradiance(renderer: Renderer, gbuffer: GBuffer, rect_light: RectLight, time,
                    samples: int = DEFAULT_AREA_SAMPLES, seed: int = 0,
                    max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """Shadowed irradiance of a rectangular light per unit emitted radiance, by stratified light samples.

    The area integral ``E / L = integral over the light of V(x, y) cos_x cos_y / |x - y|^2 dA_y``
    (``cos_x = max(0, n . w)`` at the receiver with the shading normal ``n``, ``cos_y =
    max(0, n_L . -w)`` at the light, ``|n_L . w|`` if ``two_sided``; ``w`` the unit direction to
    the light point ``y``) estimated from the same stratified points and shadow rays as
    :func:`area_shadow`: ``A / S * sum_s V_s cos_x,s cos_y,s / r_s^2``, each sample with its own
    distance, cosines and visibility ray. Unbiased for every ``samples`` (1 included: one
    uniform point on the light), so the mean of 1-sample estimates converges to the
    many-sample one. Without occluders it converges to Lambert's closed form for a polygon
    (``tests/data_gen/test_shading_model.py``). Multiply by the light's RGB radiance for the
    irradiance; divide by pi (Lambertian BRDF) for outgoing radiance per unit albedo.

    Args:
        renderer, gbuffer, time, seed, max_rays: as :func:`ambient_occlusion`; the receiver
            cosine uses the G-buffer's ``normal`` layer (the geometric normal decides only which
            side a sample lies on).
        rect_light: the :class:`RectLight`.
        samples: light samples per pixel, a perfect square (``n x n`` strata).
    Returns:
        ``(B, 1, H, W)`` float32, >= 0, world units^0 (area / distance^2: a solid-angle
        measure); background pixels 0.
    """
    if not isinstance(rect_light, RectLight):
        raise SettingsError(f"area_irradiance: expected a RectLight, got {type(rect_light).__name__}")
    rays = _rect_light_rays(renderer, gbuffer, rect_light, time, samples, seed, max_rays,
                            need_shading=gbuffer.normal is not None)
    flat, shape = next(rays)
    n_light = torch.as_tensor(rect_light.normal, dtype=torch.float64)
    total = torch.zeros(len(flat), dtype=torch.float64)
    for a, z, d, dist, lit, shade in rays:
        d64 = d.to(torch.float64)
        cos_x = (d64 * shade[:, None].to(torch.float64)).sum(-1).clamp_min(0.0) if shade is not None \
            else torch.ones_like(dist)  # no shading normal: the front test alone (geometric cosine > 0)
        cos_y = -(d64 @ n_light)
        cos_y = cos_y.abs() if rect_light.two_sided else cos_y.clamp_min(0.0)
        r2 = dist.clamp_min(LIGHT_MIN_DISTANCE) ** 2
        total[a:z] = torch.where(lit, cos_x * cos_y / r2, 0.0).sum(1)
    return _scatter(flat, total * (rect_light.area / samples), shape)


def lights_of(scene, kind) -> list:
    """The scene's lights of class ``kind`` (or a tuple of classes), in scene order."""
    return [li for li in scene.lights if isinstance(li, kind)]


__all__ = [
    "ambient_occlusion", "hard_shadow", "area_shadow", "area_irradiance", "fibonacci_lattice", "jittered_strata",
    "cosine_hemisphere", "orthonormal_basis", "pixel_shifts", "lights_of",
    "ray_chunks", "DEFAULT_AO_RAYS", "DEFAULT_AREA_SAMPLES", "MAX_RAYS_PER_CHUNK", "LIGHT_TMAX_RELATIVE",
    "LIGHT_MIN_DISTANCE",
]

# One-bounce indirect light lives in reference_indirect (which imports this module's ray helpers); its
# names are served from here lazily, so either module may be imported first.
_INDIRECT = ("DEFAULT_INDIRECT_SAMPLES", "direct_irradiance", "path_traced_indirect", "vpl_indirect")


def __getattr__(name: str):
    if name in _INDIRECT:
        from . import reference_indirect
        return getattr(reference_indirect, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
