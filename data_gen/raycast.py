"""The Embree backend: ray casting, G-buffers with analytic motion vectors, light-view depth.

How the geometry is held (built once per :class:`Renderer`, never re-uploaded per frame):

* all STATIC objects are merged into one Embree scene, with a per-triangle map back to
  ``(object id, local triangle id)``;
* each MOVING object gets its own Embree scene in its own (centred) object frame. A ray is traced
  against it after transforming the ray into that frame with ``upload_from_render(t)``; the
  direction is left unnormalised, so the ray parameter stays the world-space parameter and the
  nearest hit over all scenes is a plain ``min`` over ``t``. The current nearest ``t`` is passed as
  Embree's ``tfar`` so traversal stops early, and only rays that meet the object's bounding
  sphere at time ``t`` are traced against it at all.

Precision ("render space"): every vertex is uploaded relative to a fixed ``Renderer.origin``
(float64, the centre of the scene's bounds at t = 0), and each moving object relative to the
centre of its own rest bounds. Rays are moved into render space in float64 before the float32
cast, and per-pixel geometry is computed in float32 in render space with matrices formed in
float64 (so their translations are small). A scene 1e5 units from the origin thus keeps its
float32 precision; only the absolute world positions that the caller asks for (``position``
layers) carry the float32 rounding of their magnitude, unless rendered with ``dtype=float64``.

Embree facts relied on (embreex 4.4): ``run`` takes float32 C-contiguous ``(N, 3)`` arrays,
releases the GIL, updates ``dists`` in place, reports misses with ``geomID = -1``; ``OCCLUDED``
with ``output=0`` returns 0 where occluded and -1 where not. There is no tnear (origins are
offset instead, :func:`offset_ray_origin`), no instancing and no ray masks.
"""

from __future__ import annotations

import math
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from tctorch import Camera, GBuffer
from tctorch.camera import halton_jitter, look_at
from tctorch.checks import check_dtype, check_float, check_shape
from tctorch.errors import SettingsError, ShapeError

from .scene import DirectionalLight, PointLight, RectLight, Scene, SpotLight

EMBREE_NO_HIT_T = 1e37  # Embree's initial tfar: finite "no hit yet", a valid traversal bound
BOUNDING_SPHERE_MARGIN = 1e-4  # relative radius inflation: float32 rays grazing a bounding sphere are never culled
RAY_OFFSET_RELATIVE = 1e-5  # ~80 float32 ulps of max(|p|, scale): covers the rounding of a stored
#                             hit point and Embree's own float32 intersection error
PREV_DEPTH_MIN = 1e-9  # view z (world units) at or below which a point is behind a camera: its projection is undefined
MIN_CHUNK_RAYS = 4096  # smallest ray chunk handed to a worker (per-call overhead of run() is ~us)
CHUNKS_PER_THREAD = 4  # more chunks than threads so uneven chunks (sky vs dense mesh) balance out
LIGHT_MAP_MAX_FOV = 120.0  # degrees: a point/area light inside the scene bounds frames this cone toward the centre


# --------------------------------------------------------------------------------------- helpers
def offset_ray_origin(points: torch.Tensor, normals: torch.Tensor, scale: float | None = None) -> torch.Tensor:
    """Move ray origins off a surface: ``points + eps * normals``.

    ``eps = RAY_OFFSET_RELATIVE * max(max_k |p_k|, scale)`` per point, so the offset grows with the
    magnitude of the (float32) coordinates and with the scene size (``scale``, world units,
    default 1). Offset along the normal of the side the new ray leaves from (e.g. the G-buffer's
    camera-facing normal for shadow and AO rays).

    Args:
        points: ``(..., 3)`` float, world units.
        normals: ``(..., 3)`` float, unit.
    Returns:
        ``(..., 3)`` offset points, dtype of ``points``.

    >>> offset_ray_origin(torch.zeros(2, 3), torch.tensor([[0., 0., 1.]] * 2), 10.0)[0].tolist()
    [0.0, 0.0, 9.999999747378752e-05]
    """
    check_float(points, "points")
    check_float(normals, "normals")
    if points.shape[-1:] != (3,) or normals.shape != points.shape:
        raise ShapeError(f"offset_ray_origin: expected points and normals (..., 3) of one shape, "
                         f"got {tuple(points.shape)} and {tuple(normals.shape)}")
    s = 1.0 if scale is None else float(scale)
    mag = points.abs().amax(dim=-1, keepdim=True).clamp_min(s)
    return points + (RAY_OFFSET_RELATIVE * mag) * normals.to(points.dtype)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` float64 (vectorised; zero-area fans give 0)."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    vn = np.zeros_like(vertices)
    for k in range(3):
        for c in range(3):
            vn[:, c] += np.bincount(faces[:, k], weights=fn[:, c], minlength=len(vertices))
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, n, out=np.zeros_like(vn), where=n > 0)


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals ``(T, 3)`` float64, counter-clockwise winding (trimesh's orientation)."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    n = np.linalg.norm(fn, axis=1, keepdims=True)
    return np.divide(fn, n, out=np.zeros_like(fn), where=n > 0)


def _translation(v) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def _rotation_of(m: np.ndarray) -> np.ndarray:
    """The rotation of a rigid ``s R`` linear part, ``(3, 3)`` float64."""
    r = m[:3, :3]
    return r / (abs(np.linalg.det(r)) ** (1.0 / 3.0))


@dataclass(frozen=True)
class Hits:
    """Nearest hits of ``N`` rays (see :meth:`Renderer.trace`).

    Fields (misses hold the value in brackets):
        t: ``(N,)`` float32, world distance along the unit direction [+inf].
        object_id: ``(N,)`` int32, index into ``scene.objects`` [-1].
        primitive_id: ``(N,)`` int32, triangle index within the object's mesh [-1].
        barycentric: ``(N, 2)`` float32, (u, v): point = (1-u-v) v0 + u v1 + v v2 [0].
        geometric_normal: ``(N, 3)`` float32, world-space unit face normal in the mesh's own
            (counter-clockwise) orientation, not flipped toward the ray [0].
        position: ``(N, 3)`` world-space hit point ``o + t d``, dtype of the origins [0].
    """

    t: torch.Tensor
    object_id: torch.Tensor
    primitive_id: torch.Tensor
    barycentric: torch.Tensor
    geometric_normal: torch.Tensor
    position: torch.Tensor

    @property
    def hit(self) -> torch.Tensor:
        """``(N,)`` bool."""
        return self.object_id >= 0


@dataclass
class _Slot:
    """One Embree scene: slot 0 holds the merged static objects, slots 1.. one moving object each."""

    scene: object
    object_index: int  # -1 for the static slot
    centre: np.ndarray  # (3,) float64: upload frame = rest frame - centre (static: render origin)
    radius: float  # bounding-sphere radius about the centre (moving objects)
    tri_offset: int  # first global triangle of this slot


class Renderer:
    """Ray casts a :class:`~data_gen.scene.Scene` with Embree; see the module doc for the design.

    Args:
        scene: the scene (its meshes are uploaded once, here).
        threads: worker threads for tracing (Embree releases the GIL); 1 traces inline.
        robust: Embree's robust mode (watertight edges, ~20% slower).
        origin: render-space origin, ``(3,)`` world units; default the centre of the scene's
            bounds at t = 0 (keeps float32 precision for scenes far from the world origin).

    Attributes:
        scene_builds: number of Embree scenes built so far (it does not grow with rendering).
        origin: ``(3,)`` float64.
        scale: world-space radius of the scene's bounds at t = 0 (for ray offsets).
    """

    def __init__(self, scene: Scene, threads: int = 2, robust: bool = False, origin=None):
        if not isinstance(scene, Scene):
            raise SettingsError(f"Renderer: expected a Scene, got {type(scene).__name__}")
        if not isinstance(threads, int) or threads < 1:
            raise SettingsError(f"Renderer.threads: expected an int >= 1, got {threads!r}")
        self.scene = scene
        self.threads = threads
        self.robust = bool(robust)
        self.scene_builds = 0
        b = scene.bounds(0.0)
        self.origin = 0.5 * (b[0] + b[1]) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self.scale = max(float(0.5 * np.linalg.norm(b[1] - b[0])), 1e-12)
        self._pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
        if self._pool is not None:
            weakref.finalize(self, self._pool.shutdown, wait=False)
        self._dirs_cache: dict = {}
        self._build()

    # ------------------------------------------------------------------------------- building
    def _new_scene(self, vertices: np.ndarray, faces: np.ndarray):
        s = rtcore_scene.EmbreeScene(robust=self.robust)
        TriangleMesh(s, np.ascontiguousarray(vertices, dtype=np.float32),
                     np.ascontiguousarray(faces, dtype=np.int32))
        self.scene_builds += 1
        return s

    def _build(self):
        objs = self.scene.objects
        verts, faces, vnorm, fnorm, tri_obj, tri_local = [], [], [], [], [], []
        slots: list[_Slot] = []
        vbase = tbase = 0

        def add(v_local, f, i):
            nonlocal vbase, tbase
            verts.append(v_local)
            faces.append(f.astype(np.int64) + vbase)
            vnorm.append(_vertex_normals(v_local, f))
            fnorm.append(_face_normals(v_local, f))
            tri_obj.append(np.full(len(f), i, np.int32))
            tri_local.append(np.arange(len(f), dtype=np.int32))
            vbase += len(v_local)
            tbase += len(f)

        static = self.scene.static_objects
        if static:
            start = tbase
            for i in static:
                add(np.asarray(objs[i].mesh.vertices, np.float64) - self.origin, np.asarray(objs[i].mesh.faces), i)
            v_all = np.concatenate(verts[-len(static):])
            f_all = np.concatenate(faces[-len(static):]) - (vbase - len(v_all))
            slots.append(_Slot(self._new_scene(v_all, f_all), -1, self.origin.copy(), math.inf, start))
        for i in self.scene.moving_objects:
            v = np.asarray(objs[i].mesh.vertices, np.float64)
            lo, hi = v.min(0), v.max(0)
            c = 0.5 * (lo + hi)
            vl = v - c
            r = float(np.sqrt((vl * vl).sum(1).max()))
            f = np.asarray(objs[i].mesh.faces)
            slots.append(_Slot(self._new_scene(vl, f), i, c, r, tbase))
            add(vl, f, i)
        self._slots = slots
        self._static_slot = 0 if static else -1
        self._vertices = torch.from_numpy(np.concatenate(verts).astype(np.float32))
        self._faces = torch.from_numpy(np.concatenate(faces))
        self._vnormals = torch.from_numpy(np.concatenate(vnorm).astype(np.float32))
        self._fnormals = torch.from_numpy(np.concatenate(fnorm).astype(np.float32))
        self._tri_object = torch.from_numpy(np.concatenate(tri_obj))
        self._tri_local = torch.from_numpy(np.concatenate(tri_local))
        self._slot_tri_offset = torch.tensor([s.tri_offset for s in slots], dtype=torch.int64)
        self._albedo = torch.tensor([o.albedo for o in objs], dtype=torch.float32)

    # ----------------------------------------------------------------------------- transforms
    def render_from_upload(self, slot: int, t: float) -> np.ndarray:
        """``(4, 4)`` float64 from a slot's upload frame to render space at time ``t``."""
        s = self._slots[slot]
        if s.object_index < 0:
            return np.eye(4)
        w = self.scene.world_from_object(s.object_index, t)
        return _translation(-self.origin) @ w @ _translation(s.centre)

    def to_render(self, points_world: torch.Tensor) -> torch.Tensor:
        """World points ``(..., 3)`` to render space (``- origin``), computed in float64, float32 out."""
        return (points_world.to(torch.float64) - torch.from_numpy(self.origin)).to(torch.float32)

    # ------------------------------------------------------------------------------ tracing
    def _chunks(self, n: int) -> list[slice]:
        if self._pool is None or n <= MIN_CHUNK_RAYS:
            return [slice(0, n)]
        k = min(self.threads * CHUNKS_PER_THREAD, max(1, n // MIN_CHUNK_RAYS))
        edges = np.linspace(0, n, k + 1).astype(np.int64)
        return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]

    def _map(self, fn, n: int):
        chunks = self._chunks(n)
        if self._pool is None or len(chunks) == 1:
            for c in chunks:
                fn(c)
            return
        for f in [self._pool.submit(fn, c) for c in chunks]:
            f.result()

    def _sphere_candidates(self, o: np.ndarray, d: np.ndarray, tcur: np.ndarray, centre: np.ndarray,
                           radius: float) -> np.ndarray:
        """Indices of rays whose segment [0, tcur) meets the sphere (render space, float32 math)."""
        r = np.float32(radius * (1.0 + BOUNDING_SPHERE_MARGIN))
        oc = centre.astype(np.float32) - o
        dd = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - r * r
        disc = b * b - dd * c
        ok = disc >= 0
        sq = np.sqrt(np.maximum(disc, 0))
        ok &= (b + sq) >= 0  # far root ahead of the origin
        ok &= (b - sq) < tcur * dd  # near root before the current nearest hit
        return np.flatnonzero(ok)

    def _trace_np(self, o: np.ndarray, d: np.ndarray, time: float, tmax: np.ndarray | None):
        """Nearest hit in render space. o, d: (N, 3) float32 C-contiguous; d need not be unit.

        Returns numpy arrays: t (N,) float32 in units of |d| (EMBREE_NO_HIT_T on miss), slot
        (N,) int32 (-1 miss), prim (N,) int32 local to the slot, u, v (N,) float32.
        """
        n = len(o)
        t = np.full(n, EMBREE_NO_HIT_T, np.float32) if tmax is None else np.array(tmax, np.float32).copy()
        slot = np.full(n, -1, np.int32)
        prim = np.full(n, -1, np.int32)
        u = np.zeros(n, np.float32)
        v = np.zeros(n, np.float32)
        moving = [(k, s, self.render_from_upload(k, time)) for k, s in enumerate(self._slots) if s.object_index >= 0]

        def work(c: slice):
            oc, dc, tc = o[c], d[c], t[c]
            if self._static_slot >= 0:
                r = self._slots[self._static_slot].scene.run(oc, dc, dists=tc, output=1)
                h = r["geomID"] >= 0
                slot[c][h] = self._static_slot
                prim[c][h] = r["primID"][h]
                u[c][h] = r["u"][h]
                v[c][h] = r["v"][h]
            for k, s, m in moving:
                idx = self._sphere_candidates(oc, dc, tc, m[:3, 3], s.radius * (abs(np.linalg.det(m[:3, :3])) ** (1 / 3)))
                if len(idx) == 0:
                    continue
                inv = np.linalg.inv(m)
                a = inv[:3, :3].astype(np.float32)
                ou = np.ascontiguousarray(oc[idx] @ a.T + inv[:3, 3].astype(np.float32))
                du = np.ascontiguousarray(dc[idx] @ a.T)
                tk = tc[idx]
                r = s.scene.run(ou, du, dists=tk, output=1)
                h = r["geomID"] >= 0
                hi = idx[h]
                tc[hi] = tk[h]
                slot[c][hi] = k
                prim[c][hi] = r["primID"][h]
                u[c][hi] = r["u"][h]
                v[c][hi] = r["v"][h]

        self._map(work, n)
        return t, slot, prim, u, v

    def _prep_rays(self, origins, directions, name="origins"):
        check_float(origins, name)
        check_float(directions, "directions")
        d = check_shape(origins, ["N", 3], name)
        check_shape(directions, ["N", 3], "directions", d)
        o = np.ascontiguousarray(self.to_render(origins.detach().cpu()).numpy())
        dr = np.ascontiguousarray(directions.detach().cpu().to(torch.float32).numpy())
        return o, dr

    def _prep_tmax(self, tmax, n):
        if tmax is None:
            return None
        tm = torch.as_tensor(tmax, dtype=torch.float32).detach().cpu()
        if tm.dim() == 0:
            tm = tm.expand(n)
        if tm.shape != (n,):
            raise ShapeError(f"tmax: expected a scalar or ({n},), got {tuple(tm.shape)}")
        if bool(torch.isnan(tm).any()) or bool((tm < 0).any()):
            raise SettingsError("tmax: expected values >= 0 (inf allowed), got NaN or negative entries")
        return tm.clamp_max(EMBREE_NO_HIT_T).numpy()

    def _moving_rows(self, slot: torch.Tensor):
        """``[(k, rows)]`` for every moving slot ``k`` hit by some ray (rows: int64 indices)."""
        out = []
        for k, s in enumerate(self._slots):
            if s.object_index >= 0:
                rows = (slot == k).nonzero().squeeze(1)
                if len(rows):
                    out.append((k, rows))
        return out

    def _matrix(self, k: int, time: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Float32 ``(A, b, R)``: render_from_upload = [A | b] of slot ``k`` and its rotation R."""
        m = self.render_from_upload(k, time)
        f = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        return f(m[:3, :3]), f(m[:3, 3]), f(_rotation_of(m))

    def trace(self, origins: torch.Tensor, directions: torch.Tensor, time: float, tmax=None) -> Hits:
        """Nearest hits of ``N`` world-space rays at scene time ``time``.

        Args:
            origins: ``(N, 3)`` float32/float64, world units (float64 keeps precision far from
                the origin; no tnear: offset the origins with :func:`offset_ray_origin`).
            directions: ``(N, 3)`` float, world space, unit length (so ``t`` is a distance).
            time: scene time in seconds (places the moving objects).
            tmax: None, a scalar or ``(N,)``: ignore hits farther than this.
        Returns:
            :class:`Hits` (CPU tensors).
        """
        o, d = self._prep_rays(origins, directions)
        n = len(o)
        t, slot, prim, u, v = self._trace_np(o, d, float(time), self._prep_tmax(tmax, n))
        t, slot, prim = torch.from_numpy(t), torch.from_numpy(slot).long(), torch.from_numpy(prim)
        hit = slot >= 0
        tri = torch.where(hit, self._slot_tri_offset[slot.clamp_min(0)] + prim.long(), 0)
        obj = torch.where(hit, self._tri_object[tri], -1)
        lp = torch.where(hit, self._tri_local[tri], -1)
        gn = self._fnormals[tri]
        for k, rows in self._moving_rows(slot):
            gn[rows] = gn[rows] @ self._matrix(k, float(time))[2].T
        gn = gn * hit[:, None]
        tt = torch.where(hit, t, torch.inf)
        dt = origins.dtype if origins.dtype in (torch.float32, torch.float64) else torch.float32
        pos = origins.detach().cpu().to(dt) + torch.where(hit, t, 0).to(dt)[:, None] * directions.detach().cpu().to(dt)
        pos = pos * hit[:, None]
        bary = torch.stack((torch.from_numpy(u), torch.from_numpy(v)), 1) * hit[:, None]
        return Hits(tt, obj.to(torch.int32), lp.to(torch.int32), bary, gn, pos)

    def occluded(self, origins: torch.Tensor, directions: torch.Tensor, time: float, tmax) -> torch.Tensor:
        """Shadow rays: ``(N,)`` bool, True where any geometry lies on the ray within ``(0, tmax)``.

        Args as :meth:`trace`; ``tmax`` is a scalar or ``(N,)`` world distance (e.g. to the light;
        ``inf`` for directional lights). Offset the origins off their surface first.
        """
        o, d = self._prep_rays(origins, directions)
        n = len(o)
        tm = self._prep_tmax(tmax, n)
        if tm is None:
            tm = np.full(n, EMBREE_NO_HIT_T, np.float32)
        occ = np.zeros(n, bool)
        moving = [(s, self.render_from_upload(k, float(time))) for k, s in enumerate(self._slots) if s.object_index >= 0]

        def work(c: slice):
            oc, dc, tc = o[c], d[c], tm[c]
            oo = occ[c]
            if self._static_slot >= 0:
                r = self._slots[self._static_slot].scene.run(oc, dc, dists=tc.copy(), query="OCCLUDED", output=0)
                oo |= np.asarray(r) == 0
            for s, m in moving:
                free = np.flatnonzero(~oo)
                if len(free) == 0:
                    break
                sub = self._sphere_candidates(oc[free], dc[free], tc[free], m[:3, 3],
                                              s.radius * (abs(np.linalg.det(m[:3, :3])) ** (1 / 3)))
                if len(sub) == 0:
                    continue
                idx = free[sub]
                inv = np.linalg.inv(m)
                a = inv[:3, :3].astype(np.float32)
                ou = np.ascontiguousarray(oc[idx] @ a.T + inv[:3, 3].astype(np.float32))
                du = np.ascontiguousarray(dc[idx] @ a.T)
                r = s.scene.run(ou, du, dists=tc[idx].copy(), query="OCCLUDED", output=0)
                oo[idx] |= np.asarray(r) == 0

        self._map(work, n)
        return torch.from_numpy(occ)
