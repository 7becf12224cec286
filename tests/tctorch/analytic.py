"""A tiny analytic ray caster for tests: planes and spheres moving with constant velocity.

Everything is intersected in float64 from a :class:`tctorch.Camera`, so the G-buffers are exact
ground truth (to ~1e-12 relative) and can be cast to any dtype; far-from-origin scenes keep their
precision because the hit distance is solved from camera-relative quantities.

    scene = AnalyticScene([Plane((0, 1, 0), (0, -1, 0), 0), Sphere((0, 0, 5), 1.0, 1, velocity=(1, 0, 0))])
    gb = scene.render(camera, time=1.0, prev=(prev_camera, 0.0), dtype=torch.float32)
    seen = scene.visible_at(gb_world_points_prev, prev_camera, 0.0)   # ground-truth visibility

Layers produced: hit, depth, distance, position (world, minus ``origin``), normal (world, facing
the camera), object_id, and with ``prev``: motion (backward, pixels, jitter-free), prev_depth,
plus ``render(...).prev_position`` via :meth:`AnalyticScene.previous_points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tctorch import Camera, GBuffer
from tctorch.core.camera import pixel_grid, transform_points

RAY_EPS = 1e-9  # relative: ignore hits closer than this fraction of the scene scale (self-hits)
VISIBLE_REL_TOL = 1e-6  # relative distance agreement for "the same surface point is visible"


def _v(x):
    return torch.as_tensor(x, dtype=torch.float64)


@dataclass
class Plane:
    """Infinite plane through ``point`` with unit ``normal``; moves with ``velocity`` (units/time)."""

    point: tuple
    normal: tuple
    object_id: int
    velocity: tuple = (0.0, 0.0, 0.0)

    def intersect(self, o, d, time):
        p0 = _v(self.point) + _v(self.velocity) * time
        n = _v(self.normal)
        n = n / n.norm()
        den = d @ n
        t = ((p0 - o) @ n) / torch.where(den == 0, torch.full_like(den, 1e-300), den)
        normal = n.expand(d.shape)
        return t, normal


@dataclass
class Sphere:
    """Sphere at ``center`` (at time 0) of ``radius``; moves with ``velocity`` (units/time)."""

    center: tuple
    radius: float
    object_id: int
    velocity: tuple = (0.0, 0.0, 0.0)

    def intersect(self, o, d, time):
        c = _v(self.center) + _v(self.velocity) * time
        oc = o - c
        b = (d * oc).sum(-1)
        cc = (oc * oc).sum(-1) - self.radius ** 2
        disc = b * b - cc
        sq = torch.sqrt(disc.clamp_min(0))
        t = torch.where(disc >= 0, -b - sq, torch.full_like(b, -1.0))
        x = o + t[..., None] * d
        normal = (x - c) / self.radius
        return t, normal


class AnalyticScene:
    """A list of :class:`Plane` / :class:`Sphere` objects (ids >= 0)."""

    def __init__(self, objects, origin=(0.0, 0.0, 0.0)):
        self.objects = list(objects)
        self.origin = _v(origin)  # subtracted from exported positions

    def velocity(self, object_id: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` velocity of each id (0 for background)."""
        v = torch.zeros(object_id.shape + (3,), dtype=torch.float64)
        for ob in self.objects:
            v[object_id == ob.object_id] = _v(ob.velocity)
        return v

    def trace(self, o, d, time):
        """Nearest hit of rays ``o, d`` ``(..., 3)`` float64: (t, normal, object_id); t = inf on a miss."""
        scale = float(o.abs().max()) + 1.0
        best = torch.full(d.shape[:-1], float("inf"), dtype=torch.float64)
        nrm = torch.zeros(d.shape, dtype=torch.float64)
        oid = torch.full(d.shape[:-1], -1, dtype=torch.int64)
        for ob in self.objects:
            t, n = ob.intersect(o, d, time)
            take = (t > RAY_EPS * scale) & (t < best)
            best = torch.where(take, t, best)
            nrm = torch.where(take[..., None], n, nrm)
            oid = torch.where(take, torch.full_like(oid, ob.object_id), oid)
        return best, nrm, oid

    def world_points(self, camera: Camera, time: float):
        """``(B, H, W, 3)`` float64 world hit points (NaN-free: background gets 0), t, normal, id."""
        o, d = camera.rays_world(jittered=True, dtype=torch.float64)
        t, n, oid = self.trace(o, d, time)
        hit = torch.isfinite(t)
        x = torch.where(hit[..., None], o + torch.where(hit, t, 0.0)[..., None] * d, 0.0)
        n = torch.where((n * d).sum(-1, keepdim=True) > 0, -n, n)  # face the camera
        n = torch.where(hit[..., None], n, 0.0)
        return x, t, n, oid, hit

    def render(self, camera: Camera, time: float, prev=None, dtype=torch.float32) -> GBuffer:
        """G-buffer of ``camera`` at ``time``; with ``prev=(prev_camera, prev_time)`` also motion, prev_depth."""
        x, t, n, oid, hit = self.world_points(camera, time)
        xv = transform_points(camera.view_from_world, x)
        inf = torch.tensor(float("inf"), dtype=torch.float64)
        depth = torch.where(hit, xv[..., 2], inf)
        layers = dict(
            hit=hit[:, None],
            depth=depth[:, None].to(dtype),
            distance=torch.where(hit, t, inf)[:, None].to(dtype),
            position=torch.where(hit[..., None], x - self.origin, 0.0).permute(0, 3, 1, 2).to(dtype),
            normal=n.permute(0, 3, 1, 2).to(dtype),
            object_id=oid.to(torch.int32)[:, None],
        )
        if prev is not None:
            pcam, ptime = prev
            xp = self.previous_points(x, oid, time, ptime)
            q, zp = pcam.world_to_pixel(xp)
            g = pixel_grid(camera.height, camera.width, torch.float64)[None] + camera.jitter[:, None, None, :]
            mot = torch.where(hit[..., None], q - g, 0.0)
            layers["motion"] = mot.permute(0, 3, 1, 2).to(dtype)
            layers["prev_depth"] = torch.where(hit, zp, inf)[:, None].to(dtype)
        return GBuffer(**layers)

    def previous_points(self, x, oid, time, prev_time):
        """World points ``x`` ``(..., 3)`` of objects ``oid`` moved back from ``time`` to ``prev_time``."""
        return x - self.velocity(oid) * (time - prev_time)

    def visible_at(self, points, oid, camera: Camera, time: float) -> torch.Tensor:
        """``(B, H, W)`` bool: world ``points`` ``(B, H, W, 3)`` of object ``oid`` are seen by ``camera`` at ``time``.

        Traces from the camera's eye (perspective) to each point and compares the first hit's
        distance and object id; points behind the camera or outside its image count as unseen.
        """
        eye = camera.position[:, None, None, :].expand_as(points)
        dvec = points - eye
        dist = dvec.norm(dim=-1)
        d = dvec / dist.clamp_min(1e-300)[..., None]
        t, _, hid = self.trace(eye, d, time)
        q, z = camera.world_to_pixel(points)
        inside = ((z > 0) & (q[..., 0] >= 0) & (q[..., 0] < camera.width)
                  & (q[..., 1] >= 0) & (q[..., 1] < camera.height))
        same = (hid == oid) & ((t - dist).abs() <= VISIBLE_REL_TOL * dist.clamp_min(1.0))
        return same & inside


def default_scene(offset=(0.0, 0.0, 0.0), moving=True) -> AnalyticScene:
    """A floor, a back wall and two spheres (one moving along x when ``moving``), shifted by ``offset``."""
    o = _v(offset)

    def p(*xyz):
        return tuple((_v(xyz) + o).tolist())

    return AnalyticScene([
        Plane(p(0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0),  # floor at y = 1 (y down in this scene)
        Plane(p(0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 1),  # back wall
        Sphere(p(-0.5, 0.2, 6.0), 0.8, 2, velocity=(0.6, 0.0, 0.0) if moving else (0.0, 0.0, 0.0)),
        Sphere(p(1.5, 0.4, 8.0), 0.6, 3),
    ], origin=offset)


def camera_at(eye, target, width=48, height=32, fov=60.0, offset=(0.0, 0.0, 0.0), jitter=None) -> Camera:
    """A y-down-world camera (``up = -y``) at ``eye`` looking at ``target``, both shifted by ``offset``."""
    from tctorch.core.camera import look_at
    o = _v(offset)
    v = look_at(_v(eye) + o, _v(target) + o, up=(0.0, -1.0, 0.0))
    return Camera.from_fov(fov, width, height, v, jitter=jitter)
