"""Ray-traced ground truth of one-bounce diffuse indirect light (re-exported by :mod:`data_gen.reference`).

Both return the indirect irradiance ``E`` (W/m^2 per channel, ``(B, 3, H, W)`` float32, 0 at
background pixels) at the G-buffer's surface points, as :func:`tctorch.techniques.ism.indirect`
does (the outgoing diffuse radiance is ``albedo / pi * E``):

* :func:`vpl_indirect` — the same VPLs and the same formula as the ISM gather
  (:func:`tctorch.techniques.ism.vpl_geometry`, with its 1/r^2 clamp), with exact Embree visibility:
  one shadow ray per (pixel, VPL) pair whose unshadowed term is non-zero. Against it, an ISM's error
  is its visibility error alone.
* :func:`path_traced_indirect` — the light that reaches each pixel after exactly one diffuse
  bounce: ``samples`` cosine-weighted rays about the pixel's shading normal; at each hit ``y`` the
  direct irradiance of every light (one shadow ray per light; an area light by one stratified
  point per sample), so ``E = mean over rays of albedo(y) E_direct(y)`` (the cosine pdf cancels
  the cosine and pi). Unbiased (up to ray offsets); rays that leave the geometric surface's
  hemisphere count 0 (the surface blocks them). Against it, an estimate's error is its total error
  (VPL count, the clamp and visibility).

Sampling as :mod:`data_gen.reference`: a Fibonacci lattice moved per pixel by its own
Cranley-Patterson shift, depending only on ``seed`` and the pixel's flat index (bit-reproducible
whatever the chunking); rays in chunks of at most ``max_rays``.
"""

from __future__ import annotations

import math

import torch

from tctorch import GBuffer
from tctorch.core.camera import orthonormal_basis
from tctorch.core.checks import check_int
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError
from tctorch.techniques.ism import DEFAULT_MIN_DISTANCE, VPLs, surface_points, vpl_geometry

from .raycast import Renderer, offset_ray_origin
from .reference import (
    LIGHT_TMAX_RELATIVE,
    MAX_RAYS_PER_CHUNK,
    TINY_DISTANCE,
    cosine_hemisphere,
    fibonacci_lattice,
    pixel_shifts,
    ray_chunks,
)
from .scene import DirectionalLight, PointLight, RectLight, SpotLight

__all__ = ["vpl_indirect", "path_traced_indirect", "direct_irradiance", "DEFAULT_INDIRECT_SAMPLES"]

DEFAULT_INDIRECT_SAMPLES = 256  # rays per pixel: the estimate's relative noise ~ 1/16 of the bounce's spread
LIGHT_SHIFT_SALT = 0x1D1  # seed offset of the light-sample shifts (decorrelated from the direction shifts)


def _hit_points(gbuffer: GBuffer, time, renderer: Renderer):
    """Flat hit indices, per-point frame index, float64 points, shading and geometric normals (camera side)."""
    if not isinstance(renderer, Renderer):
        raise SettingsError(f"renderer: expected a data_gen Renderer, got {type(renderer).__name__}")
    flat, p, n = surface_points(gbuffer)
    b, h, w = gbuffer.shape
    geo = gbuffer.geometric_normal if gbuffer.geometric_normal is not None else gbuffer.normal
    g = geo.permute(0, 2, 3, 1).reshape(-1, 3)[flat].to(torch.float64)
    p, n = p.to(torch.float64), n.to(torch.float64)
    if g.numel() and not bool(torch.isfinite(g).all()):
        raise NonFiniteError("gbuffer: the geometric_normal layer has NaN/Inf at hit pixels")
    if isinstance(time, torch.Tensor):
        time = time.reshape(-1).tolist()
    times = [float(time)] * b if isinstance(time, (int, float)) else [float(x) for x in time]
    if len(times) != b:
        raise ShapeError(f"time: expected a number or {b} times, got {len(times)}")
    frame = torch.div(flat, h * w, rounding_mode="floor")
    return flat, frame, p, n, g, times


def _image(flat: torch.Tensor, values: torch.Tensor, shape) -> torch.Tensor:
    b, h, w = shape
    out = torch.zeros(b * h * w, 3, dtype=torch.float32)
    out[flat] = values.to(torch.float32)
    return out.reshape(b, h, w, 3).permute(0, 3, 1, 2).contiguous()


def vpl_indirect(renderer: Renderer, gbuffer: GBuffer, vpls: VPLs, time,
                 min_distance: float = DEFAULT_MIN_DISTANCE, max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """Indirect irradiance of ``vpls`` with exact visibility (module notes).

    Args:
        renderer: the scene's renderer; gbuffer: ``B`` frames of it (``hit``, ``position``, ``normal``,
            ``geometric_normal`` if present, for the ray offsets); time: seconds (one or ``B``).
        vpls: the VPLs (e.g. :meth:`data_gen.vpl.VPLSampler.vpls` at ``time``; one set for every frame).
        min_distance: the 1/r^2 clamp, world units (use the ISM's ``settings.min_distance`` to compare).
        max_rays: shadow rays per trace call.
    Returns:
        ``(B, 3, H, W)`` float32, W/m^2.
    """
    max_rays = check_int(max_rays, "max_rays", 1)
    flat, frame, p, n, g, times = _hit_points(gbuffer, time, renderer)
    if not isinstance(vpls, VPLs):
        raise SettingsError(f"vpls: expected tctorch VPLs, got {type(vpls).__name__}")
    nv = len(vpls)
    acc = torch.zeros(len(flat), 3, dtype=torch.float64)
    if nv and len(flat):
        origins = offset_ray_origin(p, g, renderer.scale)
        vp = vpls.position.to(torch.float64)
        flux = vpls.flux.to(torch.float64)
        v64 = VPLs(vp, vpls.normal.to(torch.float64), flux, vpls.key)
        for f, a, z in ray_chunks(frame, gbuffer.shape[0], nv, max_rays):
            term, _ = vpl_geometry(p[a:z], n[a:z], v64, float(min_distance))
            pi, li = (term > 0).nonzero(as_tuple=True)
            if len(pi):
                v = vp[li] - origins[a + pi]
                dist = torch.linalg.vector_norm(v, dim=-1)
                d = (v / dist.clamp_min(TINY_DISTANCE)[:, None]).to(torch.float32)
                tmax = (dist * (1.0 - LIGHT_TMAX_RELATIVE)).to(torch.float32)
                occ = renderer.occluded(origins[a + pi], d, times[f], tmax)
                term[pi[occ], li[occ]] = 0.0
            acc[a:z] = term @ flux
    return _image(flat, acc, gbuffer.shape)


def direct_irradiance(renderer: Renderer, points: torch.Tensor, normals: torch.Tensor, time: float,
                      uv: torch.Tensor) -> torch.Tensor:
    """Direct irradiance ``(P, 3)`` float64 (W/m^2) at surface points from every light of the scene at ``time``.

    Args:
        points: ``(P, 3)`` float64 world units, already offset off their surface; normals: ``(P, 3)``
            unit (the side that receives); uv: ``(P, 2)`` in [0, 1): the point sampled on each area light.
    One shadow ray per point and light; a point-like light's irradiance is exact, an area light's is a
    one-sample estimate ``L A cos_y cos_l / r^2``.
    """
    out = torch.zeros(len(points), 3, dtype=torch.float64)
    for light in renderer.scene.lights_at(float(time)):
        inten = torch.as_tensor(light.intensity, dtype=torch.float64)
        if isinstance(light, DirectionalLight):
            d = -torch.as_tensor(light.direction, dtype=torch.float64).expand_as(points)
            weight = (d * normals).sum(-1).clamp_min(0)
            tmax = torch.full((len(points),), math.inf)
            dist = None
        else:
            if isinstance(light, RectLight):
                q = torch.as_tensor(light.points(uv.numpy()), dtype=torch.float64)
            else:
                q = torch.as_tensor(light.position, dtype=torch.float64).expand_as(points)
            v = q - points
            dist = torch.linalg.vector_norm(v, dim=-1)
            d = v / dist.clamp_min(TINY_DISTANCE)[:, None]
            cos_y = (d * normals).sum(-1).clamp_min(0)
            weight = cos_y / dist.clamp_min(TINY_DISTANCE) ** 2
            if isinstance(light, RectLight):
                cos_l = -(d @ torch.as_tensor(light.normal, dtype=torch.float64))
                cos_l = cos_l.abs() if light.two_sided else cos_l.clamp_min(0)
                weight = weight * cos_l * light.area
            elif isinstance(light, SpotLight):
                axis = torch.as_tensor(light.direction, dtype=torch.float64)
                weight = weight * ((-d @ axis) >= math.cos(math.radians(light.cone_angle)))
            elif not isinstance(light, PointLight):
                raise SettingsError(f"direct_irradiance: unknown light {type(light).__name__}")
            tmax = dist * (1.0 - LIGHT_TMAX_RELATIVE)
        live = (weight > 0).nonzero().squeeze(1)
        if len(live) == 0:
            continue
        occ = renderer.occluded(points[live], d[live].to(torch.float32), time, tmax[live].to(torch.float32))
        w = torch.zeros_like(weight)
        w[live] = weight[live] * (~occ)
        out += w[:, None] * inten
    return out


def path_traced_indirect(renderer: Renderer, gbuffer: GBuffer, time, samples: int = DEFAULT_INDIRECT_SAMPLES,
                         seed: int = 0, max_rays: int = MAX_RAYS_PER_CHUNK) -> torch.Tensor:
    """One-bounce diffuse indirect irradiance by path tracing (module notes).

    Args:
        renderer, gbuffer, time: as :func:`vpl_indirect`.
        samples: cosine-weighted rays per pixel (>= 1); seed: the per-pixel pattern shifts.
        max_rays: rays per trace call (each sample costs one ray and one shadow ray per light).
    Returns:
        ``(B, 3, H, W)`` float32, W/m^2.
    """
    samples = check_int(samples, "samples", 1)
    max_rays = check_int(max_rays, "max_rays", 1)
    seed = check_int(seed, "seed", 0)
    flat, frame, p, n, g, times = _hit_points(gbuffer, time, renderer)
    b, h, w = gbuffer.shape
    acc = torch.zeros(len(flat), 3, dtype=torch.float64)
    if len(flat) == 0:
        return _image(flat, acc, gbuffer.shape)
    origins = offset_ray_origin(p, g, renderer.scale)
    shift_d = pixel_shifts(seed, b * h * w)[flat]
    shift_l = pixel_shifts(seed + LIGHT_SHIFT_SALT, b * h * w)[flat]
    pattern = fibonacci_lattice(samples)
    albedo = torch.tensor([o.albedo for o in renderer.scene.objects], dtype=torch.float64)
    for f, a, z in ray_chunks(frame, b, samples, max_rays):
        k = z - a
        u = torch.frac(pattern[None] + shift_d[a:z, None])  # (k, R, 2)
        local = cosine_hemisphere(u)
        nn_ = n[a:z]
        t1, t2 = orthonormal_basis(nn_)
        d = local[..., :1] * t1[:, None] + local[..., 1:2] * t2[:, None] + local[..., 2:] * nn_[:, None]
        above = (d * g[a:z, None]).sum(-1) > 0
        o = origins[a:z, None].expand(-1, samples, -1).reshape(-1, 3)
        hits = renderer.trace(o, d.reshape(-1, 3).to(torch.float32), times[f])
        ok = hits.hit & above.reshape(-1)
        rows = ok.nonzero().squeeze(1)
        contrib = torch.zeros(k * samples, 3, dtype=torch.float64)
        if len(rows):
            gy = hits.geometric_normal[rows].to(torch.float64)
            dy = d.reshape(-1, 3)[rows]
            gy = gy * torch.where((gy * dy).sum(-1, keepdim=True) > 0, -1.0, 1.0)
            y = offset_ray_origin(hits.position[rows].to(torch.float64), gy, renderer.scale)
            luv = torch.frac(pattern.flip(0)[None] + shift_l[a:z, None]).reshape(-1, 2)[rows]
            e = direct_irradiance(renderer, y, gy, times[f], luv)
            contrib[rows] = albedo[hits.object_id[rows].long()] * e
        acc[a:z] = contrib.reshape(k, samples, 3).mean(1)
    return _image(flat, acc, gbuffer.shape)
