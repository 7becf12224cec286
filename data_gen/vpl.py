"""Virtual point lights and surface point samples of a scene, for imperfect shadow maps.

* :class:`VPLSampler`: ``N`` VPLs shot from the scene's lights by Embree rays
  (:meth:`data_gen.raycast.Renderer.trace`). Each VPL slot keeps its random numbers (which light,
  where on it, which direction) across frames, so at every time the same light paths are traced
  again: with still lights and geometry the VPLs stay put, with a moving light they slide with it.
  :meth:`VPLSampler.advance` re-draws a fraction of the slots (round-robin), which gives each of
  them a new ``key`` (a new point subset in its map). Deterministic per ``seed``.
* :class:`SurfaceSampler`: an area-weighted point sampling of every object's surface in its object
  space (``trimesh.sample.sample_surface``), each point with its area, shuffled once into one list
  and moved with its object by :meth:`SurfaceSampler.points`.

Flux: a slot picks light ``l`` with probability ``p_l`` proportional to its power (the mean over
the colour channels) and carries ``power_l / (N p_l)`` watts; the VPL at the hit point carries that
times the albedo of the surface hit (``light power x albedo / N`` for one light). A slot whose ray
leaves the scene is dead: flux 0 (it stays in the set so that ``N`` and the keys stay fixed).
Powers: point ``4 pi I``; spot ``2 pi (1 - cos cone) I``; rectangle ``pi L A`` per emitting side;
directional ``E pi R^2`` over a disk of radius ``R`` (the scene's bounding radius, with a margin)
facing the light, outside the scene.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from tctorch.core.camera import orthonormal_basis
from tctorch.core.checks import check_int, check_range
from tctorch.core.errors import SettingsError
from tctorch.techniques.ism import ScenePoints, VPLs

from .raycast import Renderer, offset_ray_origin
from .reference import cosine_hemisphere
from .scene import DirectionalLight, PointLight, RectLight, SpotLight

__all__ = ["VPLSampler", "SurfaceSampler", "light_power", "DEFAULT_VPLS", "DEFAULT_POINTS",
           "DIRECTIONAL_DISK_MARGIN", "SLOT_RANDOMS"]

DEFAULT_VPLS = 256  # VPLs: where Ritschel et al.'s ISM still shows artefacts; the benchmark sweeps 64-1024
DEFAULT_POINTS = 1 << 16  # scene points: 64 k, enough for 64 disjoint subsets of 1024
DIRECTIONAL_DISK_MARGIN = 1.05  # the directional light's disk is this x the scene's bounding radius
SLOT_RANDOMS = 5  # random numbers per VPL slot: light choice, 2 for the origin, 2 for the direction


def light_power(light, scene_radius: float) -> np.ndarray:
    """``(3,)`` float64 emitted power (watts per channel) of a light (module notes)."""
    if isinstance(light, PointLight):
        return 4.0 * math.pi * light.intensity
    if isinstance(light, SpotLight):
        return 2.0 * math.pi * (1.0 - math.cos(math.radians(light.cone_angle))) * light.intensity
    if isinstance(light, RectLight):
        return math.pi * light.area * light.intensity * (2.0 if light.two_sided else 1.0)
    if isinstance(light, DirectionalLight):
        r = DIRECTIONAL_DISK_MARGIN * scene_radius
        return math.pi * r * r * light.intensity
    raise SettingsError(f"light_power: unknown light {type(light).__name__}")


def _emit(light, u: torch.Tensor, centre: np.ndarray, radius: float):
    """Ray origins ``(n, 3)`` float64 and unit directions ``(n, 3)`` float64 from ``(n, 4)`` randoms."""
    n = len(u)
    dt = torch.float64
    if isinstance(light, (PointLight, SpotLight)):
        o = torch.as_tensor(light.position, dtype=dt).expand(n, 3)
        if isinstance(light, PointLight):
            z = 1.0 - 2.0 * u[:, 2]
        else:
            z = 1.0 - u[:, 2] * (1.0 - math.cos(math.radians(light.cone_angle)))
        rr = (1.0 - z * z).clamp_min(0).sqrt()
        phi = 2.0 * math.pi * u[:, 3]
        local = torch.stack((rr * torch.cos(phi), rr * torch.sin(phi), z), -1)
        axis = torch.tensor([0.0, 0.0, 1.0], dtype=dt) if isinstance(light, PointLight) else \
            torch.as_tensor(light.direction, dtype=dt)
    elif isinstance(light, RectLight):
        o = torch.as_tensor(light.points(u[:, :2].numpy()), dtype=dt)
        v = u[:, 2]
        axis = torch.as_tensor(light.normal, dtype=dt)
        if light.two_sided:  # the lower half of the randoms picks the back side
            back = v < 0.5
            v = torch.where(back, 2.0 * v, 2.0 * v - 1.0)
        local = cosine_hemisphere(torch.stack((v, u[:, 3]), -1))
        if light.two_sided:
            local = torch.where(back[:, None], local * torch.tensor([1.0, 1.0, -1.0], dtype=dt), local)
    else:  # directional: a disk facing the light, outside the scene's bounding sphere
        d = torch.as_tensor(light.direction, dtype=dt)
        t1, t2 = orthonormal_basis(d[None])
        r = DIRECTIONAL_DISK_MARGIN * radius * u[:, 0].sqrt()
        phi = 2.0 * math.pi * u[:, 1]
        o = torch.as_tensor(centre, dtype=dt) - 2.0 * DIRECTIONAL_DISK_MARGIN * radius * d \
            + (r * torch.cos(phi))[:, None] * t1 + (r * torch.sin(phi))[:, None] * t2
        return o, d.expand(n, 3)
    t1, t2 = orthonormal_basis(axis[None])
    d = local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:] * axis
    return o, d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


class VPLSampler:
    """``count`` VPLs of a renderer's scene (module notes), kept across frames.

    Args:
        renderer: the scene's :class:`~data_gen.raycast.Renderer` (its ``trace``).
        count: VPL slots ``N`` (>= 0).
        seed: the random numbers of the slots and of every re-sampling (same seed, same VPLs).
        resample_fraction: the fraction of the slots :meth:`advance` re-draws per call, in [0, 1]
            (``round(fraction N)`` slots, the next ones in turn).
    """

    def __init__(self, renderer: Renderer, count: int = DEFAULT_VPLS, seed: int = 0,
                 resample_fraction: float = 0.0):
        if not isinstance(renderer, Renderer):
            raise SettingsError(f"renderer: expected a data_gen Renderer, got {type(renderer).__name__}")
        self.renderer = renderer
        self.count = check_int(count, "count", 0)
        self.seed = check_int(seed, "seed", 0)
        self.resample_fraction = check_range(resample_fraction, "resample_fraction", 0.0, 1.0)
        self._gen = torch.Generator().manual_seed(self.seed)
        self._u = torch.rand(self.count, SLOT_RANDOMS, generator=self._gen, dtype=torch.float64)
        self._generation = torch.zeros(self.count, dtype=torch.int64)
        self._next = 0
        self.advances = 0

    @property
    def keys(self) -> torch.Tensor:
        """``(N,)`` int64: slot ``i`` in its ``g``-th draw has key ``i + N g``."""
        return torch.arange(self.count, dtype=torch.int64) + self.count * self._generation

    def advance(self) -> torch.Tensor:
        """Re-draw ``round(resample_fraction N)`` slots (the next in turn); returns their ``(k,)`` indices."""
        k = int(round(self.resample_fraction * self.count))
        idx = (self._next + torch.arange(k)) % max(self.count, 1)
        if k:
            self._u[idx] = torch.rand(k, SLOT_RANDOMS, generator=self._gen, dtype=torch.float64)
            self._generation[idx] += 1
            self._next = (self._next + k) % self.count
        self.advances += 1
        return idx

    def vpls(self, time: float) -> VPLs:
        """The VPLs at scene time ``time`` (lights from ``scene.lights_at``), float32 CPU tensors."""
        scene, r = self.renderer.scene, self.renderer
        lights = scene.lights_at(float(time))
        n = self.count
        pos = torch.zeros(n, 3, dtype=torch.float64)
        nrm = torch.zeros(n, 3, dtype=torch.float64)
        nrm[:, 1] = 1.0
        flux = torch.zeros(n, 3, dtype=torch.float64)
        if n == 0 or not lights:
            return VPLs(pos.float(), nrm.float(), flux.float(), self.keys)
        power = np.stack([light_power(li, r.scale) for li in lights])  # (L, 3)
        mean = power.mean(1)
        if not mean.sum() > 0:
            return VPLs(pos.float(), nrm.float(), flux.float(), self.keys)
        prob = mean / mean.sum()
        choice = np.searchsorted(np.cumsum(prob), self._u[:, 0].numpy(), side="right").clip(0, len(lights) - 1)
        albedo = torch.tensor([o.albedo for o in scene.objects], dtype=torch.float64)
        for li_index, light in enumerate(lights):
            rows = torch.from_numpy(np.flatnonzero(choice == li_index))
            if len(rows) == 0 or prob[li_index] == 0:
                continue
            o, d = _emit(light, self._u[rows, 1:], r.origin, r.scale)
            hits = r.trace(o, d.to(torch.float32), time)
            hit = hits.hit
            gn = hits.geometric_normal.to(torch.float64)
            side = torch.where((gn * d).sum(-1, keepdim=True) > 0, -1.0, 1.0)  # face the incoming ray
            gn = gn * side
            p = offset_ray_origin(hits.position.to(torch.float64), gn, r.scale)
            carried = torch.as_tensor(power[li_index] / (n * prob[li_index]), dtype=torch.float64)
            a = albedo[hits.object_id.clamp_min(0).long()]
            pos[rows] = torch.where(hit[:, None], p, o)
            nrm[rows] = torch.where(hit[:, None], gn, nrm[rows])
            flux[rows] = torch.where(hit[:, None], carried * a, torch.zeros_like(a))
        return VPLs(pos.float(), nrm.float(), flux.float(), self.keys)


class SurfaceSampler:
    """An area-weighted point sampling of every object's surface, moved with the objects.

    Args:
        scene: the :class:`~data_gen.scene.Scene`.
        count: points in all (each object gets a share proportional to its area, at least 1).
        seed: the sampling and the shuffle (same seed, same points).

    Attributes:
        object_index: ``(M,)`` int64, the object of each point; ``local``: ``(M, 3)`` float64 object-space
        points; ``local_normal``: ``(M, 3)`` float64 unit face normals (the mesh's orientation);
        ``local_area``: ``(M,)`` float64 rest-frame area per point.
    """

    def __init__(self, scene, count: int = DEFAULT_POINTS, seed: int = 0):
        self.scene = scene
        count = check_int(count, "count", len(scene.objects))
        seed = check_int(seed, "seed", 0)
        areas = np.array([float(o.mesh.area) for o in scene.objects])
        share = np.maximum(1, np.floor(count * areas / max(areas.sum(), 1e-300)).astype(np.int64))
        share[np.argmax(areas)] += max(0, count - int(share.sum()))
        locs, nrms, area, obj = [], [], [], []
        for i, (o, k) in enumerate(zip(scene.objects, share)):
            pts, face = trimesh.sample.sample_surface(o.mesh, int(k), seed=seed * 7919 + i)
            locs.append(np.asarray(pts, dtype=np.float64))
            nrms.append(np.asarray(o.mesh.face_normals, dtype=np.float64)[face])
            area.append(np.full(len(pts), areas[i] / max(len(pts), 1)))
            obj.append(np.full(len(pts), i, dtype=np.int64))
        perm = np.random.default_rng(seed).permutation(int(sum(len(x) for x in locs)))
        self.local = torch.from_numpy(np.concatenate(locs)[perm])
        self.local_normal = torch.from_numpy(np.concatenate(nrms)[perm])
        self.local_area = torch.from_numpy(np.concatenate(area)[perm])
        self.object_index = torch.from_numpy(np.concatenate(obj)[perm])

    def __len__(self) -> int:
        return len(self.local)

    def points(self, time: float) -> ScenePoints:
        """:class:`~tctorch.techniques.ism.ScenePoints` at scene time ``time`` (float32 world space)."""
        pos = self.local.clone()
        nrm = self.local_normal.clone()
        area = self.local_area.clone()
        for i in self.scene.moving_objects:
            rows = self.object_index == i
            m = torch.from_numpy(self.scene.world_from_object(i, float(time)))
            lin = m[:3, :3]
            scale2 = float(torch.linalg.det(lin)) ** (2.0 / 3.0)
            pos[rows] = pos[rows] @ lin.T + m[:3, 3]
            nrm[rows] = nrm[rows] @ lin.T / math.sqrt(scale2)
            area[rows] = area[rows] * scale2
        return ScenePoints(pos.float(), nrm.float(), area.float())
