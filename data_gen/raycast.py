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
cast; per-pixel geometry is computed in float32 relative to the ray origin (the eye) with
matrices formed in float64 (so their translations are small). A scene 1e5 units from the origin
thus keeps its float32 precision; only the absolute world positions that the caller asks for
(``position`` layers) carry the float32 rounding of their magnitude, unless rendered with
``dtype=float64``.

Speed: rays are cut into chunks of ``CHUNK_RAYS`` handled by ``threads`` workers; each worker
traces its chunk and computes its G-buffer columns right away, so both cores work on Embree
traversal and on the per-pixel math, with the GIL released in both. Camera rays go to Embree as
strided views (the eye broadcast, the planar directions transposed): no per-frame ray arrays.
Per triangle one 64-byte record (corner normals, face normal, ids) is read per hit. The
per-pixel math runs in the compiled kernel of :mod:`data_gen.raycast_native` (one pass per
chunk, vectorized, streaming stores; see benchmarks/raycast.py) when it is available, else in planar
numpy (:meth:`Renderer._shade_np`), which is its reference: both perform the same float32
operations in the same order (no BLAS, no fused multiply-add) and give the same bits.

Embree facts relied on (embreex 4.4): ``run`` takes float32 ``(N, 3)`` arrays of any strides,
releases the GIL, updates ``dists`` in place, reports misses with ``geomID = -1``; ``OCCLUDED``
with ``output=0`` returns 0 where occluded and -1 where not. There is no tnear (origins are
offset instead, :func:`offset_ray_origin`), no instancing and no ray masks.
"""

from __future__ import annotations

import math
import sys
import threading
import weakref
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import numpy as np
import torch
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from tctorch import Camera, GBuffer
from tctorch.core.camera import halton_jitter, look_at
from tctorch.core.checks import check_float, check_range, check_shape
from tctorch.core.errors import SettingsError, ShapeError
from tctorch.techniques.shadows import ShadowMap

from . import raycast_native
from .scene import DirectionalLight, PointLight, RectLight, Scene, SpotLight

__all__ = ["EMBREE_NO_HIT_T", "BOUNDING_SPHERE_MARGIN", "RAY_OFFSET_RELATIVE", "PREV_DEPTH_MIN", "CHUNK_RAYS",
           "MIN_CHUNK_RAYS", "CHUNK_ALIGN", "CHUNKS_PER_THREAD", "CREASE_ANGLE", "TINY_NORMAL", "LIGHT_MAP_MAX_FOV",
           "SHADOW_MAP_CACHE_BYTES", "MOVING_CACHE_TIMES", "REC_FLOATS", "REC_ALIGN",
           "NATIVE_MAX_TRIANGLES", "POOL_FRAMES", "POOL_FREE_REFS",
           "offset_ray_origin", "Hits", "Renderer", "render_sequence"]

EMBREE_NO_HIT_T = 1e37  # Embree's initial tfar: finite "no hit yet", a valid traversal bound
BOUNDING_SPHERE_MARGIN = 1e-4  # relative radius inflation: float32 rays grazing a bounding sphere are never culled
RAY_OFFSET_RELATIVE = 1e-5  # ~80 float32 ulps of max(|p|, scale): covers the rounding of a stored
#                             hit point and Embree's own float32 intersection error
PREV_DEPTH_MIN = 1e-9  # view z (world units) at or below which a point is behind a camera: its projection is undefined
CHUNK_RAYS = 32768  # most rays per work item: its per-ray float32 temporaries (128 KB each) stay in cache
MIN_CHUNK_RAYS = 2048  # fewest rays per work item (a few us of Python per item must stay negligible)
CHUNK_ALIGN = 64  # rays: chunk starts are multiples of the native kernel's block (aligned streaming stores)
CHUNKS_PER_THREAD = 4  # at least this many items per thread when rays allow: uneven items (sky vs dense mesh) balance
CREASE_ANGLE = 30.0  # degrees: corners whose faces bend more than this get split (flat) normals, as auto-smooth does
TINY_NORMAL = 1e-30  # |interpolated vertex normal| at or below this is degenerate: the face normal is used
VIEW_FIT_RAYS = 9  # per image side: the rays whose segments in the scene's bounds a view-fitted map covers
VIEW_FIT_MARGIN = 0.05  # of the fitted size: what the bounds reach between neighbouring sampled rays
LIGHT_MAP_MAX_FOV = 120.0  # degrees: a point/area light inside the scene bounds frames this cone toward the centre
MOVING_CACHE_TIMES = 8  # scene times whose moving-object poses a Renderer keeps (_moving_at)
SHADOW_MAP_CACHE_BYTES = 256 << 20  # depth kept by Renderer.shadow_map: four 4096^2 float32 maps
AREA_MAP_CONE = 70.0  # degrees: an area light's point maps see 140 degrees below the light (a room's floor and walls)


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


def _normals(vertices: np.ndarray, faces: np.ndarray, crease_degrees: float = CREASE_ANGLE):
    """Unit face normals ``(3, T)`` and per-corner shading normals ``(3, 3, T)`` (corner, xyz, face), float64.

    Planar (component-major) and vectorised. Face normals follow the counter-clockwise winding
    (trimesh's orientation). Corner normals are area-weighted vertex normals where every face
    around the vertex is within ``crease_degrees / 2`` of the vertex normal (a smooth surface:
    any two faces there are within ``crease_degrees`` of each other). Around any other vertex (a
    box corner, a cylinder rim) each corner averages only the faces within ``crease_degrees`` of
    its own face, so flat faces stay flat and the smooth side of a sharp edge stays smooth.
    """
    vt = np.ascontiguousarray(np.asarray(vertices, np.float64).T)
    fk = [np.ascontiguousarray(faces[:, k], dtype=np.intp) for k in range(3)]
    p0 = vt.take(fk[0], axis=1)
    e1 = vt.take(fk[1], axis=1) - p0
    e2 = vt.take(fk[2], axis=1) - p0
    fr = np.stack([e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]])
    fl = np.sqrt((fr * fr).sum(0))
    fn = np.divide(fr, fl, out=np.zeros_like(fr), where=fl > 0)
    nv = vt.shape[1]
    vn = np.zeros((3, nv))
    for k in range(3):
        for c in range(3):
            vn[c] += np.bincount(fk[k], weights=fr[c], minlength=nv)
    vl = np.sqrt((vn * vn).sum(0))
    vn = np.divide(vn, vl, out=np.zeros_like(vn), where=vl > 0)
    cn = np.stack([vn.take(fk[k], axis=1) for k in range(3)])  # (corner, xyz, T)
    dots = (cn * fn[None]).sum(1)  # (corner, T): vertex normal . face normal
    flat = np.ascontiguousarray(faces, dtype=np.intp).ravel()  # corner id f * 3 + k
    order = np.argsort(flat, kind="stable")  # corner ids grouped by vertex
    start = np.searchsorted(flat[order], np.arange(nv + 1))
    spread = np.minimum.reduceat(dots.T.ravel()[order], np.minimum(start[:-1], len(order) - 1))
    sharp = spread < math.cos(math.radians(crease_degrees / 2.0))
    crease = np.flatnonzero(sharp[flat])  # corners at sharp vertices
    if len(crease):
        cos_c = math.cos(math.radians(crease_degrees))
        v = flat[crease]
        cnt = start[v + 1] - start[v]
        owner = np.repeat(np.arange(len(crease)), cnt)
        pos = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(start[v], cnt)
        g = order[pos] // 3  # the faces around each such corner's vertex
        f = crease[owner] // 3
        keep = (fn[:, g] * fn[:, f]).sum(0) >= cos_c
        acc = np.stack([np.bincount(owner, weights=fr[c, g] * keep, minlength=len(crease)) for c in range(3)])
        al = np.sqrt((acc * acc).sum(0))
        acc = np.where(al > 0, acc / np.where(al > 0, al, 1.0), fn[:, crease // 3])
        cn[crease % 3, :, crease // 3] = acc.T
    return fn, cn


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


@dataclass
class _Moving:
    """A moving slot at one time: float32 matrices (formed in float64) and its bounding sphere."""

    slot: int
    a: np.ndarray  # (3, 3) render_from_upload linear part
    b: np.ndarray  # (3,) render_from_upload translation
    rot: np.ndarray  # (3, 3) its rotation (normals)
    ainv: np.ndarray  # (3, 3) upload_from_render linear part
    binv: np.ndarray  # (3,)
    centre: np.ndarray  # (3,) float32 render-space sphere centre
    radius: float  # world radius
    m64: np.ndarray  # (4, 4) float64 render_from_upload (the source of the rest)


@dataclass
class _Rays:
    """Render-space rays of an image or a ray set, produced chunk by chunk.

    ``get(sl)`` returns ``(o, d, dp)``: origins and directions ``(n, 3)`` float32 (what Embree
    takes; for camera rays a stride-0 broadcast of the eye and a transposed view of ``dp``) and
    the directions planar ``(3, n)`` (what the per-pixel math reads: numpy's strided and
    inner-dimension-3 broadcasts are slow).
    """

    n: int
    eye: np.ndarray | None = None  # (3,) float32 shared origin (perspective camera) or None
    d0: np.ndarray | None = None  # (3, N) float32 cached unjittered view directions, planar
    rot: np.ndarray | None = None  # (3, 3) float32 world_from_view rotation
    shift: np.ndarray | None = None  # (3,) float32 the jitter's view-space shift, rotated: d = rot d0 + shift
    o: np.ndarray | None = None  # (N, 3) float32 origins (general rays)
    d: np.ndarray | None = None  # (N, 3) float32 directions (general rays)
    native: bool = False  # camera directions by the compiled kernel (same bits as _lin3)

    def get(self, sl: slice):
        if self.d0 is None:
            d = self.d[sl]
            return self.o[sl], d, np.ascontiguousarray(d.T)
        if self.native:
            dp = raycast_native.camera_directions(self.d0, sl, self.rot, self.shift)
        else:
            dp = _lin3(self.rot, self.d0[:, sl], self.shift)
        # Embree reads strided arrays: the planar directions seen as (n, 3), the eye broadcast
        return np.broadcast_to(self.eye, (dp.shape[1], 3)), dp.T, dp


def _f32(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64), dtype=np.float32)


def _lin3(mat: np.ndarray, x: np.ndarray, add=None) -> np.ndarray:
    """``mat @ x (+ add)`` for planar ``x`` ``(3, ...)`` float32 and a float32 ``(r, 3)`` matrix,
    summed in a fixed order, ``((m0 x0 + m1 x1) + m2 x2) + add``, unfused: the native kernel
    repeats it bit for bit (BLAS does not say how it sums or whether it fuses)."""
    out = np.empty((mat.shape[0],) + x.shape[1:], np.float32)
    tmp = np.empty(x.shape[1:], np.float32)
    for r in range(mat.shape[0]):
        np.multiply(x[0], mat[r, 0], out=out[r])
        np.multiply(x[1], mat[r, 1], out=tmp)
        out[r] += tmp
        np.multiply(x[2], mat[r, 2], out=tmp)
        out[r] += tmp
        if add is not None:
            out[r] += add[r]
    return out


_BACKGROUND = {name: (np.inf if name in ("depth", "distance", "prev_depth") else
                      -1 if name in GBuffer.INT_LAYERS else False if name == "hit" else 0)
               for name in GBuffer.CHANNELS}


def _fill(L: dict, sl: slice, miss: np.ndarray | None, mask: np.ndarray | None = None) -> None:
    """Background values into the miss pixels of columns ``sl`` of the layers ``L`` (all of
    them if ``miss`` is None; ``mask``: the same pixels as a boolean mask)."""
    few = miss is not None and 8 * len(miss) < sl.stop - sl.start
    for name, a in L.items():
        bg = _BACKGROUND[name]
        for c in range(a.shape[0]):
            if miss is None:
                a[c, sl] = bg
            elif few:
                a[c, sl][miss] = bg
            else:
                np.copyto(a[c, sl], bg, where=mask)


REC_FLOATS = 16  # floats per triangle record: 64 bytes, one cache line
REC_ALIGN = 64  # bytes: records start on cache-line boundaries
NATIVE_MAX_TRIANGLES = (2 ** 31 - 1) // REC_FLOATS  # the kernel addresses records with int32 float offsets
POOL_FRAMES = 2  # output arrays of this many past renders are kept for reuse (a caller may hold one frame of history)
POOL_FREE_REFS = 2  # sys.getrefcount of a pooled buffer nobody else holds: the pool's entry + the call's argument


def _aligned(buf: np.ndarray, shape, dtype) -> np.ndarray:
    """A C-contiguous ``(shape, dtype)`` view of the uint8 ``buf`` starting on a REC_ALIGN-byte
    boundary (the native kernel's streaming stores need aligned planes)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    skip = -buf.ctypes.data % REC_ALIGN
    return buf[skip:skip + nbytes].view(dtype).reshape(shape)


class _ArrayPool:
    """The output arrays of the last ``frames`` renders, handed out again once nothing refers to
    them any more: a frame then writes into memory that is already mapped, instead of new pages
    the kernel must fault in and zero (a visible share of a large render). A buffer is free when only the
    pool holds it: every tensor made from it (``torch.from_numpy``), their views, storages and
    ``.numpy()`` arrays keep a reference to it."""

    def __init__(self, frames: int):
        self.frames = frames
        self._entries: list[list] = []  # [uint8 buffer, frame it was last handed out in]
        self._frame = 0
        self._lock = threading.Lock()

    def next_frame(self) -> None:
        with self._lock:
            self._frame += 1
            self._entries = [e for e in self._entries if e[1] > self._frame - self.frames - 1]

    def empty(self, shape, dtype) -> np.ndarray:
        """An uninitialised aligned array (see :func:`_aligned`)."""
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize + REC_ALIGN
        with self._lock:
            for e in self._entries:
                # references: the entry, the argument and nothing else -> no tensor uses it
                if len(e[0]) == nbytes and sys.getrefcount(e[0]) == POOL_FREE_REFS:
                    e[1] = self._frame
                    return _aligned(e[0], shape, dtype)
            buf = np.empty(nbytes, np.uint8)
            self._entries.append([buf, self._frame])
            return _aligned(buf, shape, dtype)


def _record_table(cn: np.ndarray, fn: np.ndarray, obj: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Per-triangle records ``(T, 16)`` float32, 64-byte aligned, from corner normals ``(3, 3, T)``
    (corner, xyz, triangle) and face normals ``(3, T)`` (float64): columns 0-2 ``n0``, 3-5
    ``n1 - n0``, 6-8 ``n2 - n0`` (differences formed in float64, so the shading normal is
    ``n0 + u (n1 - n0) + v (n2 - n0)`` with no vertex indirection), 9-11 the face normal, 12 / 13
    the object index / local triangle index (int32 bits), 14-15 zero."""
    t = cn.shape[2]
    buf = np.zeros(t * REC_FLOATS + REC_ALIGN // 4, np.float32)
    skip = (-buf.ctypes.data % REC_ALIGN) // 4
    rec = buf[skip:skip + t * REC_FLOATS].reshape(t, REC_FLOATS)
    rec[:, 0:9] = _f32(np.concatenate([cn[0], cn[1] - cn[0], cn[2] - cn[0]])).T
    rec[:, 9:12] = _f32(fn).T
    ints = rec.view(np.int32)
    ints[:, 12] = obj
    ints[:, 13] = local
    return rec


class Renderer:
    """Ray casts a :class:`~data_gen.scene.Scene` with Embree; see the module doc for the design.

    Args:
        scene: the scene (its meshes are uploaded once, here; its objects' motions are read as
            functions of time: the poses of the last few times are kept, ``MOVING_CACHE_TIMES``).
        threads: worker threads (Embree and numpy release the GIL); 1 works inline.
        robust: Embree's robust mode (watertight edges, at some cost in speed).
        native: compute the G-buffer layers with the compiled kernel (``data_gen.raycast_native``:
            same bits as the numpy path, faster); None (default): when it is installed
            and ``TCTORCH_NATIVE`` is not ``0``; False: numpy; True: the kernel or SettingsError.
        origin: render-space origin, ``(3,)`` world units; default the centre of the scene's
            bounds at t = 0 (keeps float32 precision for scenes far from the world origin).

    Attributes:
        scene_builds: number of Embree scenes built so far (it does not grow with rendering).
        native: the ``native`` argument (None / True / False); may be changed between renders.
        origin: ``(3,)`` float64.
        scale: world-space radius of the scene's bounds at t = 0 (for ray offsets).
        triangles: total triangle count.
        shadow_map_renders, shadow_map_cache_bytes: maps rendered by :meth:`shadow_map`, and the
            bytes of depth its cache may hold.
    """

    def __init__(self, scene: Scene, threads: int = 2, robust: bool = False, origin=None, native: bool | None = None):
        if not isinstance(scene, Scene):
            raise SettingsError(f"Renderer: expected a Scene, got {type(scene).__name__}")
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise SettingsError(f"Renderer.threads: expected an int >= 1, got {threads!r}")
        if native not in (None, True, False):
            raise SettingsError(f"Renderer.native: expected None, True or False, got {native!r}")
        if native and not raycast_native.available():
            raise SettingsError("Renderer(native=True): the native kernel is unavailable: "
                                f"{raycast_native.LIBRARY.error()}")
        self.scene = scene
        self.threads = threads
        self.native = native
        self.robust = bool(robust)
        self.scene_builds = 0
        b = scene.bounds(0.0)
        self.origin = 0.5 * (b[0] + b[1]) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self._origin32 = _f32(self.origin)
        self.scale = max(float(0.5 * np.linalg.norm(b[1] - b[0])), 1e-12)
        self._pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
        if self._pool is not None:
            weakref.finalize(self, self._pool.shutdown, wait=False)
        self._dirs_cache: dict = {}
        self._moving_cache: OrderedDict = OrderedDict()  # (time, hidden) -> _moving_at's list, most recent last
        self._lock = threading.Lock()  # the moving-pose cache (renders may run on several threads)
        self._arrays = _ArrayPool(POOL_FRAMES)
        self._shadow_maps: OrderedDict = OrderedDict()
        self.shadow_map_renders = 0
        self.shadow_map_cache_bytes = SHADOW_MAP_CACHE_BYTES
        self._build()
        if native and self.triangles > NATIVE_MAX_TRIANGLES:
            raise SettingsError(f"Renderer(native=True): {self.triangles} triangles exceed the kernel's "
                                f"{NATIVE_MAX_TRIANGLES}")

    # ------------------------------------------------------------------------------- building
    def _new_scene(self, vertices: np.ndarray, faces: np.ndarray):
        s = rtcore_scene.EmbreeScene(robust=self.robust)
        TriangleMesh(s, _f32(vertices), np.ascontiguousarray(faces, dtype=np.int32))
        self.scene_builds += 1
        return s

    def _build(self):
        objs = self.scene.objects
        cnorm, fnorm, tri_obj, tri_local = [], [], [], []
        slots: list[_Slot] = []
        counts = {"t": 0}

        def add(v_local, f, i):
            fn, cn = _normals(v_local, f)
            cnorm.append(cn)
            fnorm.append(fn)
            tri_obj.append(np.full(len(f), i, np.int32))
            tri_local.append(np.arange(len(f), dtype=np.int32))
            counts["t"] += len(f)

        static = self.scene.static_objects
        if static:
            vl, fl, base = [], [], 0
            for i in static:
                v = np.asarray(objs[i].mesh.vertices, np.float64) - self.origin
                f = np.asarray(objs[i].mesh.faces, np.int64)
                vl.append(v)
                fl.append(f + base)
                base += len(v)
                add(v, f, i)
            slots.append(_Slot(self._new_scene(np.concatenate(vl), np.concatenate(fl)), -1,
                               self.origin.copy(), math.inf, 0))
        for i in self.scene.moving_objects:
            v = np.asarray(objs[i].mesh.vertices, np.float64)
            c = 0.5 * (v.min(0) + v.max(0))
            vl = v - c
            r = float(np.sqrt((vl * vl).sum(1).max()))
            f = np.asarray(objs[i].mesh.faces, np.int64)
            slots.append(_Slot(self._new_scene(vl, f), i, c, r, counts["t"]))
            add(vl, f, i)
        self._slots = slots
        self._static_slot = 0 if static else -1
        # one 64-byte record per triangle (see _record_table): a hit reads one cache line
        cn = np.concatenate(cnorm, axis=2)
        self._rec = _record_table(cn, np.concatenate(fnorm, axis=1), np.concatenate(tri_obj), np.concatenate(tri_local))
        self._albedo = _f32(np.array([o.albedo for o in objs]))  # (objects, 3)
        self._tri_offsets = np.array([s.tri_offset for s in slots], np.int64)
        self.triangles = int(len(self._rec))

    def _native_on(self) -> bool:
        """Whether ``render`` uses the compiled G-buffer kernel."""
        return self.native is not False and self.triangles <= NATIVE_MAX_TRIANGLES and raycast_native.available()

    # ----------------------------------------------------------------------------- transforms
    def render_from_upload(self, slot: int, t: float) -> np.ndarray:
        """``(4, 4)`` float64 from a slot's upload frame to render space at time ``t``."""
        s = self._slots[slot]
        if s.object_index < 0:
            return np.eye(4)
        w = self.scene.world_from_object(s.object_index, t)
        return _translation(-self.origin) @ w @ _translation(s.centre)

    def _moving_at(self, t: float, hidden: frozenset = frozenset()) -> list[_Moving]:
        """The moving slots at scene time ``t`` (less ``hidden``), kept for the last few times asked for:
        a render asks for its frame's, the previous and the next frame's poses, and the next render for
        the same ones again (a scene's motions are functions of time)."""
        key = (float(t), hidden)
        with self._lock:
            out = self._moving_cache.get(key)
            if out is not None:
                self._moving_cache.move_to_end(key)
                return out
        out = self._moving_uncached(t, hidden)
        with self._lock:
            self._moving_cache[key] = out
            while len(self._moving_cache) > MOVING_CACHE_TIMES:
                self._moving_cache.popitem(last=False)
        return out

    def _moving_uncached(self, t: float, hidden: frozenset) -> list[_Moving]:
        out = []
        for k, s in enumerate(self._slots):
            if s.object_index < 0 or s.object_index in hidden:
                continue
            m = self.render_from_upload(k, t)
            inv = np.linalg.inv(m)
            scale = abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)
            out.append(_Moving(k, _f32(m[:3, :3]), _f32(m[:3, 3]), _f32(_rotation_of(m)), _f32(inv[:3, :3]),
                               _f32(inv[:3, 3]), _f32(m[:3, 3]), s.radius * scale, m))
        return out

    def to_render(self, points_world: torch.Tensor) -> torch.Tensor:
        """World points ``(..., 3)`` to render space (``- origin``), computed in float64, float32 out."""
        return (points_world.to(torch.float64) - torch.from_numpy(self.origin)).to(torch.float32)

    # --------------------------------------------------------------------------------- workers
    def _map(self, fn, n: int):
        """Run ``fn(slice)`` over chunks of ``range(n)`` on the pool (inline for one chunk)."""
        size = min(CHUNK_RAYS, max(MIN_CHUNK_RAYS, -(-n // (self.threads * CHUNKS_PER_THREAD))))
        size = -(-size // CHUNK_ALIGN) * CHUNK_ALIGN
        edges = list(range(0, n, size)) + [n]
        chunks = [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        if self._pool is None or len(chunks) <= 1:
            for c in chunks:
                fn(c)
            return
        for f in [self._pool.submit(fn, c) for c in chunks]:
            f.result()

    @staticmethod
    def _sphere_candidates(o, d, tcur, mv: _Moving, eye=None, dd=None) -> np.ndarray:
        """Indices of rays whose segment [0, tcur) meets ``mv``'s bounding sphere (render space).

        ``eye``: the shared origin of all rays (camera rays), which makes the test a few BLAS
        passes; ``dd``: the precomputed ``|d|^2`` per ray.
        """
        r = np.float32(mv.radius * (1.0 + BOUNDING_SPHERE_MARGIN))
        if dd is None:
            dd = np.einsum("ij,ij->i", d, d)
        if eye is not None:
            oc = mv.centre - eye
            b = d @ oc
            c = np.float32(oc @ oc) - r * r
        else:
            b = d @ mv.centre - np.einsum("ij,ij->i", o, d)
            c = (np.float32(mv.centre @ mv.centre) - r * r) - np.float32(2.0) * (o @ mv.centre) \
                + np.einsum("ij,ij->i", o, o)
        disc = b * b - dd * c
        sq = np.sqrt(np.maximum(disc, 0))
        ok = disc >= 0
        ok &= (b + sq) >= 0  # far root ahead of the origin
        ok &= (b - sq) < tcur * dd  # near root before the current nearest hit
        return np.flatnonzero(ok)

    def _trace_chunk(self, o, d, t, moving: list[_Moving], eye=None, dd=None, candidates=None):
        """Nearest hit of a chunk. o, d: (n, 3) float32 render space (d need not be unit); t: (n,)
        float32 tmax in, hit parameter out (unchanged on a miss), updated in place.
        ``candidates``: optional ``{slot: row indices}`` that replaces the bounding-sphere test
        (a conservative screen rectangle for camera rays).

        The result is that of tracing the static scene, then each moving object in ``moving``
        order with the nearest ``t`` so far as its ``tfar``. Moving objects with candidates that
        come before any without are traced first, so that their hits (usually in front of the
        scene) cut the static traversal short; a static hit then takes a row only where strictly
        nearer (an exact tie stays with the moving object, as if traced after; Embree's own
        ``t <= tfar`` test is rounding-dependent at such ties).

        Returns ``(prim, u, v, hits)``: (n,) int32 triangle local to its slot (-1 miss), float32
        barycentrics, and ``[(mv, rows)]`` for the moving slots that own the nearest hit of rows;
        all other hits belong to the static slot.
        """
        n = len(o)
        early = 0  # moving[:early]: traced before the static scene
        while candidates is not None and early < len(moving) and moving[early].slot in candidates:
            early += 1
        hits = []  # (mv, rows, prim, u, v) in tracing order; a later hit of a row overrides an earlier one
        for k, mv in enumerate(moving):
            if k == early:  # the static scene, between the early and the late moving objects
                hits = self._static_pass(o, d, t, hits)
            idx = candidates[mv.slot] if k < early else self._sphere_candidates(o, d, t, mv, eye, dd)
            if len(idx) == 0:
                continue
            ou = o[idx] @ mv.ainv.T
            ou += mv.binv
            du = d[idx] @ mv.ainv.T
            tk = t[idx]
            r = self._slots[mv.slot].scene.run(ou, du, dists=tk, output=1)
            hi = np.flatnonzero(r["primID"] >= 0)
            if len(hi):
                t[idx[hi]] = tk[hi]
                hits.append((mv, idx[hi], r["primID"][hi], r["u"][hi], r["v"][hi]))
        if early == len(moving):
            hits = self._static_pass(o, d, t, hits)
        prim, u, v = hits[0][2:] if hits and hits[0][0] is None else (np.full(n, -1, np.int32), np.zeros(n, np.float32),
                                                                      np.zeros(n, np.float32))
        out = []
        owner = None  # per-row moving owner, only once two moving objects hit this chunk
        for mv, rows, pr, uu, vv in hits:
            if mv is None:
                continue
            prim[rows] = pr
            u[rows] = uu
            v[rows] = vv
            if out and owner is None:
                owner = np.full(n, -1, np.int32)
                for mv0, rows0 in out:
                    owner[rows0] = mv0.slot
            if owner is not None:
                owner[rows] = mv.slot
            out.append((mv, rows))
        if owner is not None:  # a later (nearer) moving hit steals rows from an earlier one
            out = [(mv, rows[owner[rows] == mv.slot]) for mv, rows in out]
            out = [(mv, rows) for mv, rows in out if len(rows)]
        return prim, u, v, out

    def _static_pass(self, o, d, t, hits: list) -> list:
        """Trace the static scene (tfar = ``t``, updated) after the moving ``hits`` so far; returns
        ``[(None, None, prim, u, v)] + hits`` with the rows the static scene hit strictly nearer taken
        out of the moving hits (at an exact tie the moving hit stays, as if traced after)."""
        if self._static_slot < 0:
            return hits
        tm = {id(h): t[h[1]].copy() for h in hits}  # the moving hits' t before the static pass
        r = self._slots[self._static_slot].scene.run(o, d, dists=t, output=1)
        sp = r["primID"]
        kept = []
        for h in hits:
            mv, rows, pr, uu, vv = h
            keep = ~((sp[rows] >= 0) & (t[rows] < tm[id(h)]))  # not stolen by a strictly nearer static hit
            if not keep.all():
                rows, pr, uu, vv = rows[keep], pr[keep], uu[keep], vv[keep]
            kept.append((mv, rows, pr, uu, vv))
        return [(None, None, sp, r["u"], r["v"])] + kept

    def _screen_candidates(self, cam: Camera, moving: list[_Moving], pm=None, pc=None) -> dict:
        """``{slot: (x0, x1, y0, y1)}``: pixel rectangles holding every camera ray that can meet a
        moving object's bounding sphere (from its bounding cube's projected corners, one pixel of
        margin for jitter and rounding). Slots whose cube is not wholly in front of a perspective
        camera are left out (the per-ray sphere test handles them)."""
        if cam.orthographic:
            return {}
        if pm is None:
            pm, pc = self._pixel_from_render(cam)
        out = {}
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        for mv in moving:
            pts = mv.centre.astype(np.float64) + corners * (mv.radius * (1.0 + BOUNDING_SPHERE_MARGIN))
            hq = pts @ pm.astype(np.float64).T + pc
            if not (hq[:, 2] > PREV_DEPTH_MIN).all():
                continue
            x, y = hq[:, 0] / hq[:, 2], hq[:, 1] / hq[:, 2]
            jx, jy = (float(j) for j in cam.jitter[0])
            x0 = max(int(math.floor(x.min() - 0.5 - jx)) - 1, 0)
            x1 = min(int(math.ceil(x.max() - 0.5 - jx)) + 1, cam.width - 1)
            y0 = max(int(math.floor(y.min() - 0.5 - jy)) - 1, 0)
            y1 = min(int(math.ceil(y.max() - 0.5 - jy)) + 1, cam.height - 1)
            out[mv.slot] = (x0, x1, y0, y1)
        return out

    @staticmethod
    def _rect_rows(rect, width: int, sl: slice) -> np.ndarray:
        """Row indices (within chunk ``sl`` of a row-major image) of the pixels in ``rect``."""
        x0, x1, y0, y1 = rect
        if x1 < x0 or y1 < y0:
            return np.zeros(0, np.intp)
        ya = max(y0, sl.start // width)
        yb = min(y1, (sl.stop - 1) // width)
        if yb < ya:
            return np.zeros(0, np.intp)
        flat = (np.arange(ya, yb + 1)[:, None] * width + np.arange(x0, x1 + 1)[None]).ravel()
        flat = flat[(flat >= sl.start) & (flat < sl.stop)]
        return flat - sl.start

    def _trace_np(self, rays: _Rays, time: float, tmax: np.ndarray | None = None):
        """Nearest hits of ``rays`` (full arrays t, slot, prim, u, v; t = EMBREE_NO_HIT_T on miss)."""
        n = rays.n
        t = np.full(n, EMBREE_NO_HIT_T, np.float32) if tmax is None else np.array(tmax, np.float32)
        slot = np.empty(n, np.int32)
        prim = np.empty(n, np.int32)
        u = np.empty(n, np.float32)
        v = np.empty(n, np.float32)
        moving = self._moving_at(time)

        def work(c):
            o, d, _ = rays.get(c)
            prim[c], u[c], v[c], hits = self._trace_chunk(o, d, t[c], moving, rays.eye)
            sc = slot[c]
            np.subtract(prim[c] >= 0, 1, out=sc, casting="unsafe")  # hit -> 0, miss -> -1
            if self._static_slot < 0:
                sc[:] = -1
            for mv, rows in hits:
                sc[rows] = mv.slot

        self._map(work, n)
        return t, slot, prim, u, v

    def _tri(self, prim: np.ndarray, hits) -> np.ndarray:
        """Global triangle index (intp; 0 for misses, which callers mask) from a chunk's hits."""
        tri = prim.astype(np.intp)
        for mv, rows in hits:
            tri[rows] += self._slots[mv.slot].tri_offset
        np.maximum(tri, 0, out=tri)
        return tri

    # ------------------------------------------------------------------------- low-level API
    def _prep_rays(self, origins, directions) -> _Rays:
        check_float(origins, "origins")
        check_float(directions, "directions")
        dims = check_shape(origins, ["N", 3], "origins")
        check_shape(directions, ["N", 3], "directions", dims)
        o = np.ascontiguousarray(self.to_render(origins.detach().cpu()).numpy())
        d = np.ascontiguousarray(directions.detach().cpu().to(torch.float32).numpy())
        if not (np.isfinite(o).all() and np.isfinite(d).all()):
            raise SettingsError("trace/occluded: origins and directions must be finite")
        return _Rays(len(o), o=o, d=d)

    @staticmethod
    def _prep_tmax(tmax, n) -> np.ndarray | None:
        if tmax is None:
            return None
        tm = torch.as_tensor(tmax).detach().cpu().to(torch.float32)
        if tm.dim() == 0:
            tm = tm.expand(n)
        if tm.shape != (n,):
            raise ShapeError(f"tmax: expected a scalar or ({n},), got {tuple(tm.shape)}")
        if bool(torch.isnan(tm).any()) or bool((tm < 0).any()):
            raise SettingsError("tmax: expected values >= 0 (inf allowed), got NaN or negative entries")
        return np.ascontiguousarray(tm.clamp_max(EMBREE_NO_HIT_T).numpy())

    def trace(self, origins: torch.Tensor, directions: torch.Tensor, time: float, tmax=None) -> Hits:
        """Nearest hits of ``N`` world-space rays at scene time ``time``.

        Args:
            origins: ``(N, 3)`` float32/float64, world units (float64 keeps precision far from
                the origin; there is no tnear: offset the origins with :func:`offset_ray_origin`).
            directions: ``(N, 3)`` float, world space, unit length (so ``t`` is a distance).
            time: scene time in seconds (places the moving objects).
            tmax: None, a scalar or ``(N,)``: hits at or beyond it are ignored.
        Returns:
            :class:`Hits` (CPU tensors).
        """
        rays = self._prep_rays(origins, directions)
        n = rays.n
        t, slot, prim, u, v = self._trace_np(rays, float(time), self._prep_tmax(tmax, n))
        hit = slot >= 0
        miss = ~hit
        hits = [(mv, np.flatnonzero(slot == mv.slot)) for mv in self._moving_at(float(time))]
        hits = [(mv, rows) for mv, rows in hits if len(rows)]
        tri = self._tri(prim, hits)
        rec = self._rec.take(tri, axis=0)
        obj = np.ascontiguousarray(rec[:, 12]).view(np.int32)
        lp = np.ascontiguousarray(rec[:, 13]).view(np.int32)
        gn = rec[:, 9:12].T
        for mv, rows in hits:
            gn[:, rows] = mv.rot @ gn[:, rows]
        pos = rays.o + t[:, None] * rays.d
        pos[miss] = 0
        gn[:, miss] = 0
        obj[miss] = -1
        lp[miss] = -1
        t = np.where(hit, t, np.float32(np.inf))
        dt = origins.dtype if origins.dtype == torch.float64 else torch.float32
        position = (torch.from_numpy(pos).to(dt) + torch.from_numpy(self.origin).to(dt)) \
            * torch.from_numpy(hit)[:, None]
        return Hits(torch.from_numpy(t), torch.from_numpy(obj), torch.from_numpy(lp),
                    torch.from_numpy(np.stack((u, v), 1)), torch.from_numpy(np.ascontiguousarray(gn.T)), position)

    def occluded(self, origins: torch.Tensor, directions: torch.Tensor, time: float, tmax) -> torch.Tensor:
        """Shadow rays: ``(N,)`` bool, True where any geometry lies on the ray within ``(0, tmax)``.

        Args as :meth:`trace`; ``tmax`` is a scalar or ``(N,)`` world distance (e.g. to the light;
        ``inf`` for directional lights). Offset the origins off their surface first.
        """
        rays = self._prep_rays(origins, directions)
        n = rays.n
        tm = self._prep_tmax(tmax, n)
        if tm is None:
            tm = np.full(n, EMBREE_NO_HIT_T, np.float32)
        occ = np.zeros(n, bool)
        moving = self._moving_at(float(time))

        def work(c: slice):
            o, d, tc, oo = rays.o[c], rays.d[c], tm[c], occ[c]
            if len(o) == 0:
                return
            if self._static_slot >= 0:
                r = self._slots[self._static_slot].scene.run(o, d, dists=tc.copy(), query="OCCLUDED", output=0)
                oo |= np.asarray(r) == 0
            for mv in moving:
                free = np.flatnonzero(~oo)
                if len(free) == 0:
                    break
                sub = self._sphere_candidates(o[free], d[free], tc[free], mv)
                if len(sub) == 0:
                    continue
                idx = free[sub]
                ou = o[idx] @ mv.ainv.T
                ou += mv.binv
                du = d[idx] @ mv.ainv.T
                r = self._slots[mv.slot].scene.run(ou, du, dists=tc[idx], query="OCCLUDED", output=0)
                oo[idx] |= np.asarray(r) == 0

        self._map(work, n)
        return torch.from_numpy(occ)

    # --------------------------------------------------------------------------- camera rays
    def _camera_rays(self, cam: Camera, native: bool | None = None) -> _Rays:
        """Render-space rays of a batch-1 camera over its ``H*W`` pixels (row-major).

        Perspective: one shared origin and directions with view-space ``z = 1`` (not unit), so a
        hit's ray parameter is its depth. The unjittered view directions
        (:meth:`Camera.ray_directions_view`) are cached per intrinsics and image size; the jitter
        is a constant view-space shift (the pinhole map is affine in the pixel position), and the
        rotation to world space is applied per chunk (``native``: by the compiled kernel; default
        :meth:`_native_on`). Orthographic: :meth:`Camera.rays_world` (unit directions along view z
        from the image plane, so the parameter is again the depth).
        """
        n = cam.width * cam.height
        if cam.orthographic:
            o, d = cam.rays_world(jittered=True, origin_offset=self.origin)
            return _Rays(n, o=np.ascontiguousarray(o.reshape(-1, 3).numpy()),
                         d=np.ascontiguousarray(d.reshape(-1, 3).numpy()))
        key = (cam.width, cam.height, tuple(cam.intrinsics[0].flatten().tolist()))
        d0 = self._dirs_cache.get(key)
        if d0 is None:
            d0 = cam.ray_directions_view(jittered=False, dtype=torch.float32).reshape(-1, 3).numpy()
            d0 = np.ascontiguousarray(d0.T)
            self._dirs_cache.clear()  # one image size at a time: a 1080p entry is 25 MB
            self._dirs_cache[key] = d0
        w = cam.world_from_view[0].numpy()
        shift = np.zeros(3)  # an unjittered camera's (the difference below is exactly 0 then)
        if bool(cam.jitter.any()):
            zero = torch.zeros(1, 1, 2, dtype=torch.float64)
            ones = torch.ones(1, 1, dtype=torch.float64)
            shift = (cam.pixel_to_view(zero + cam.jitter[:, None, :], ones) - cam.pixel_to_view(zero, ones))[0, 0]
            shift = shift.numpy()
        return _Rays(n, eye=_f32(w[:3, 3] - self.origin), d0=d0, rot=_f32(w[:3, :3]),
                     shift=_f32(w[:3, :3] @ shift),
                     native=self._native_on() if native is None else native)

    def _pixel_from_render(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Float32 ``(M, c)`` (formed in float64) with ``h = M p + c`` for render-space ``p``.

        Perspective: ``h = K (view_from_render p)``, pixel ``= h[:2] / h[2]``, view z ``= h[2]``.
        Orthographic: pixel ``= h[:2]``, view z ``= h[2]``. Unjittered (the intrinsics only), the
        same map as :meth:`Camera.world_to_pixel`.
        """
        m = cam.view_from_world[0].numpy() @ _translation(self.origin)
        k = cam.intrinsics[0].numpy()
        if cam.orthographic:
            a = np.vstack([k[:2, :2] @ m[:2, :3], m[2:3, :3]])
            c = np.concatenate([k[:2, :2] @ m[:2, 3] + k[:2, 2], m[2:3, 3]])
        else:
            a, c = k @ m[:3, :3], k @ m[:3, 3]
        return _f32(a), _f32(c)

    # -------------------------------------------------------------------------------- G-buffer
    def render(self, camera: Camera, time: float, prev: tuple[Camera, float] | None = None,
               next: tuple[Camera, float] | None = None, dtype: torch.dtype = torch.float32,
               layers=None, hidden=None) -> GBuffer:
        """Ray cast a G-buffer with analytic motion vectors.

        Args:
            camera: batch ``B`` (frames rendered one after another and concatenated).
            time: scene time of this frame, seconds.
            prev: ``(camera, time)`` of the previous frame (camera batch ``B`` or 1), or None.
            next: ``(camera, time)`` of the next frame, or None.
            dtype: float32 or float64 for the float layers (float64 keeps absolute positions
                exact far from the origin; the geometry is float32 in render space either way).
            layers: None (every layer) or names of ``GBuffer`` layers to render; ``hit`` is
                always rendered, the others are None in the result (and cost nothing).
            hidden: None (default) or indices of MOVING objects (``scene.moving_objects``) left out of
                this render, as if absent (rays pass them); each moving object is its own Embree scene,
                so hiding one costs nothing (data_gen.lod picks a level of detail per frame this way).

        Returns:
            :class:`tctorch.GBuffer` with every requested layer, ``(B, C, H, W)``, CPU. Per hit pixel:

            * ``depth``: view z of the hit point; ``distance``: eye-to-point distance
              (orthographic: distance from the image plane, = depth).
            * ``position``: world space, absolute (the render origin is added back: no offset).
            * ``normal`` (interpolated vertex normal) and ``geometric_normal`` (face normal): unit,
              world space, flipped together by the sign that makes the face normal face the
              camera, so ``normal`` is on the camera's side of the surface (at silhouettes it can
              still point slightly away from the camera).
            * ``albedo``: the object's; ``object_id`` / ``primitive_id``: index into
              ``scene.objects`` / triangle of its mesh; ``barycentric``: Embree's (u, v).
            * ``object_coordinates``: the hit point in its object's rest frame (static: world).
            * ``motion = pi_prev(X(t_prev)) - pi(X(t))``: X is the surface point (the object point
              carried by ``world_from_object``), pi / pi_prev the UNJITTERED projections of this
              and the previous camera; ``pi(X(t))`` equals the pixel centre plus this camera's
              jitter up to float32 rounding. So ``p + motion`` is where the point was in the
              previous frame's jitter-free image, minus this frame's jitter; motion is exactly 0
              for static geometry seen twice by the same camera.
            * ``motion_forward``: the same toward ``next``; ``prev_depth``: view z of
              ``X(t_prev)`` in the previous camera.
            * A point at or behind the previous (next) camera's eye: motion 0 there and
              ``prev_depth = +inf`` (no valid history).
            * ``prev`` None: motion 0 and ``prev_depth = depth`` (as if the previous frame were this
              one); ``next`` None: ``motion_forward`` 0.

            Background pixels: hit False, depth / distance / prev_depth ``+inf``, ids -1, the rest 0.

        A camera inside geometry just sees the inside (back faces) of the surface around it:
        nothing is culled, and the normals are flipped toward the camera as everywhere else.
        """
        if not isinstance(camera, Camera):
            raise SettingsError(f"render: camera must be a tctorch.Camera, got {type(camera).__name__}")
        if dtype not in (torch.float32, torch.float64):
            raise SettingsError(f"render: dtype must be torch.float32 or torch.float64, got {dtype}")
        if layers is None:
            want = frozenset(GBuffer.CHANNELS)
        else:
            if isinstance(layers, str) or not all(isinstance(x, str) for x in layers):
                raise SettingsError(f"render: layers must be None or a sequence of layer names, got {layers!r}")
            unknown = sorted(set(layers) - set(GBuffer.CHANNELS))
            if unknown:
                raise SettingsError(f"render: unknown layers {unknown}; known: {list(GBuffer.CHANNELS)}")
            want = frozenset(layers) | {"hit"}
        for name, other in (("prev", prev), ("next", next)):
            if other is not None:
                if not (isinstance(other, tuple) and len(other) == 2 and isinstance(other[0], Camera)):
                    raise SettingsError(f"render: {name} must be (Camera, time) or None")
                if (other[0].width, other[0].height) != (camera.width, camera.height) or \
                        len(other[0]) not in (1, len(camera)):
                    raise ShapeError(f"render: {name} camera must match the camera's image size and batch")
        for name, t in (("time", time), ("prev time", None if prev is None else prev[1]),
                        ("next time", None if next is None else next[1])):
            if t is not None and not math.isfinite(check_range(t, f"render: {name}")):
                raise SettingsError(f"render: {name} must be a finite number of seconds, got {t!r}")
        hide = self._hidden_objects(hidden)
        out = []
        for b in range(len(camera)):
            pb = None if prev is None else (prev[0][b if len(prev[0]) > 1 else 0], float(prev[1]))
            nb = None if next is None else (next[0][b if len(next[0]) > 1 else 0], float(next[1]))
            out.append(self._render_one(camera[b], float(time), pb, nb, dtype, want, hide))
        return out[0] if len(out) == 1 else GBuffer.cat(out)

    def _hidden_objects(self, hidden) -> frozenset:
        """``render``'s ``hidden`` as a frozenset of moving-object indices (SettingsError otherwise)."""
        if hidden is None:
            return frozenset()
        try:
            hide = frozenset(hidden)
        except TypeError:
            raise SettingsError(f"render: hidden must be None or object indices, got {hidden!r}") from None
        moving = set(self.scene.moving_objects)
        bad = sorted(map(repr, (i for i in hide if isinstance(i, bool) or not isinstance(i, int) or i not in moving)))
        if bad:
            raise SettingsError(f"render: hidden objects must be moving object indices {sorted(moving)}, got {bad}")
        return hide

    def _render_one(self, cam: Camera, time: float, prev, nxt, dtype, want: frozenset,
                    hidden: frozenset = frozenset()) -> GBuffer:
        h, w = cam.height, cam.width
        n = h * w
        npd = np.float64 if dtype == torch.float64 else np.float32
        native = self._native_on()
        rays = self._camera_rays(cam, native)
        moving = self._moving_at(time, hidden)
        kof = {mv.slot: k for k, mv in enumerate(moving)}
        pm, pc = self._pixel_from_render(cam)
        ortho = cam.orthographic
        others = []
        for other, name in ((prev, "motion"), (nxt, "motion_forward")):
            if other is None or not (name in want or (name == "motion" and "prev_depth" in want)):
                others.append(None)
                continue
            m2, c2 = self._pixel_from_render(other[0])
            same = other[0].orthographic == ortho and np.array_equal(m2, pm) and np.array_equal(c2, pc)
            rel = {}
            for mv, mv2 in zip(moving, self._moving_at(other[1], hidden)):
                r64 = mv2.m64 @ np.linalg.inv(mv.m64)
                rel[mv.slot] = (_f32(r64[:3, :3]), _f32(r64[:3, 3]))
            others.append((m2, c2, other[0].orthographic, same, rel))
        eye = rays.eye
        rects = self._screen_candidates(cam, moving, pm, pc)
        sphere_test = any(mv.slot not in rects for mv in moving)  # a ray test needs |d|^2
        self._arrays.next_frame()
        L = {name: self._arrays.empty((c, n), np.int32 if name in GBuffer.INT_LAYERS
                                      else bool if name == "hit" else npd)
             for name, c in GBuffer.CHANNELS.items() if name in want}
        frame = None
        if native:
            frame = raycast_native.frame_args(
                n, pm, pc, ortho, others, self._origin32, self.origin, moving, self._slots, self._rec, self._albedo,
                self._tri_offsets, L, npd, PREV_DEPTH_MIN, TINY_NORMAL)

        def work(sl: slice):
            with np.errstate(all="ignore"):  # misses compute on triangle 0 and are overwritten below
                shade(sl)

        def shade(sl: slice):
            o, d, dp = rays.get(sl)
            m = len(o)
            dd = None
            if sphere_test or not native:
                dd = dp[0] * dp[0]
                dd += dp[1] * dp[1]
                dd += dp[2] * dp[2]
            t = np.full(m, EMBREE_NO_HIT_T, np.float32)
            cand = {k: self._rect_rows(rc, w, sl) for k, rc in rects.items()}
            prim, u, v, hits = self._trace_chunk(o, d, t, moving, eye, dd, cand)
            skip = [spec is None or (spec[3] and not hits) for spec in others]
            if native:
                owner = None
                if hits:
                    owner = np.full(m, -1, np.int32)
                    for mv, r in hits:
                        owner[r] = kof[mv.slot]
                base = eye if eye is not None else np.ascontiguousarray(o.T)
                raycast_native.chunk(frame, sl, dp, base, eye is None, t, prim, u, v, owner, skip)
                return
            self._shade_np(L, sl, eye, o, dp, dd, t, prim, u, v, hits, pm, pc, ortho, others, skip, npd)

        self._map(work, n)
        return GBuffer(**{k: torch.from_numpy(a).reshape(1, a.shape[0], h, w) for k, a in L.items()})

    def _shade_np(self, L, sl, eye, o, dp, dd, t, prim, u, v, hits, pm, pc, ortho, others, skip, npd):
        """The G-buffer columns ``sl`` of a traced chunk, in planar numpy (the reference for the
        native kernel, which repeats every float32 operation below in the same order)."""
        m = len(t)
        hit = prim >= 0
        if "hit" in L:
            L["hit"][0, sl] = hit
        miss = np.flatnonzero(~hit)
        if len(miss) == m:
            _fill(L, sl, None)
            return
        tri = self._tri(prim, hits)
        rec = self._rec.take(tri, axis=0)  # (m, 16): one cache line per ray
        # surface point relative to the ray origin: e = t d (render space, camera-relative)
        e = dp
        e *= t
        base = eye[:, None] if eye is not None else np.ascontiguousarray(o.T)  # ray origins, render space
        with_pos = "position" in L or "object_coordinates" in L
        if with_pos:
            pos = L["position"][:, sl] if "position" in L else np.empty((3, m), npd)
            np.add(e, base + self._origin32[:, None] if npd == np.float32 else base.astype(npd) + self.origin[:, None],
                   out=pos)
        if "object_coordinates" in L:
            oc = L["object_coordinates"][:, sl]
            oc[:] = pos
            for mv, r in hits:
                p_r = e[:, r] + (base if eye is not None else base[:, r])
                oc[:, r] = _lin3(mv.ainv, p_r, mv.binv).astype(npd) + self._slots[mv.slot].centre[:, None]
        if "normal" in L or "geometric_normal" in L:
            # normals: interpolated corner normals and the face normal, flipped to face the camera
            ns = np.empty((3, m), np.float32)
            tmp = np.empty(m, np.float32)
            for c in range(3):  # (n0 + u (n1 - n0)) + v (n2 - n0), per triangle
                np.multiply(rec[:, 3 + c], u, out=ns[c])
                np.add(rec[:, c], ns[c], out=ns[c])
                np.multiply(rec[:, 6 + c], v, out=tmp)
                ns[c] += tmp
            ng = np.ascontiguousarray(rec[:, 9:12].T)
            for mv, r in hits:
                ns[:, r] = _lin3(mv.rot, ns[:, r])
                ng[:, r] = _lin3(mv.rot, ng[:, r])
            dn = ng[0] * e[0]  # the sign of n . d (t > 0)
            dn += ng[1] * e[1]
            dn += ng[2] * e[2]
            sign = np.where(dn > 0, np.float32(-1.0), np.float32(1.0))
            if "geometric_normal" in L:
                np.multiply(ng, sign, out=L["geometric_normal"][:, sl])
            if "normal" in L:
                nrm = ns[0] * ns[0]
                nrm += ns[1] * ns[1]
                nrm += ns[2] * ns[2]
                np.sqrt(nrm, out=nrm)
                bad = np.flatnonzero(nrm <= np.float32(TINY_NORMAL))
                nrm[bad] = 1.0
                np.divide(sign, nrm, out=nrm)
                nl = L["normal"][:, sl]
                np.multiply(ns, nrm, out=nl)
                if len(bad):
                    nl[:, bad] = ng[:, bad] * sign[bad]
        need_q = any(k in L for k in ("depth", "motion", "motion_forward", "prev_depth")) or \
            ("distance" in L and ortho)
        if need_q:
            # projection (unjittered) of base + e, depth
            hq = _lin3(pm, e, _lin3(pm, base, pc))
            z = hq[2]
            if ortho:
                qx, qy = hq[0], hq[1]
            else:
                qx = hq[0] / z
                qy = hq[1] / z
            if "depth" in L:
                L["depth"][0, sl] = z
        if "distance" in L:
            if ortho:
                L["distance"][0, sl] = z
            else:
                np.sqrt(dd, out=dd)
                np.multiply(dd, t, out=L["distance"][0, sl])
        # motion toward prev / next
        for k, name in enumerate(("motion", "motion_forward")):
            pd = L.get("prev_depth") if name == "motion" else None
            if name not in L and pd is None:
                continue
            mo = L[name][:, sl] if name in L else np.empty((2, m), npd)
            if skip[k]:
                mo[:] = 0  # no other frame, or static points seen by an unchanged camera
                if pd is not None:
                    pd[0, sl] = z
                continue
            m2, c2, ortho2, _, rel = others[k]
            h2 = _lin3(m2, e, _lin3(m2, base, c2))
            for mv, r in hits:  # moving points: p2 = a p + b with p = base + e
                a, b = rel[mv.slot]
                p_r = e[:, r] + (base if eye is not None else base[:, r])
                h2[:, r] = _lin3(m2, _lin3(a, p_r, b), c2)
            z2 = h2[2]
            if ortho2:
                np.subtract(h2[0], qx, out=mo[0])
                np.subtract(h2[1], qy, out=mo[1])
            else:
                h2[0] /= z2
                h2[1] /= z2
                np.subtract(h2[0], qx, out=mo[0])
                np.subtract(h2[1], qy, out=mo[1])
                behind = np.flatnonzero(~(z2 > np.float32(PREV_DEPTH_MIN)))
                if len(behind):
                    mo[:, behind] = 0
                    z2[behind] = np.inf
            if pd is not None:
                pd[0, sl] = z2
        # ids, albedo, barycentrics
        if "object_id" in L or "albedo" in L:
            obj = np.ascontiguousarray(rec[:, 12]).view(np.int32)
            if "object_id" in L:
                L["object_id"][0, sl] = obj
            if "albedo" in L:
                L["albedo"][:, sl] = self._albedo.take(obj, axis=0).T
        if "primitive_id" in L:
            L["primitive_id"][0, sl] = rec[:, 13].view(np.int32)
        if "barycentric" in L:
            L["barycentric"][0, sl] = u
            L["barycentric"][1, sl] = v
        if len(miss):
            _fill(L, sl, miss, ~hit)

    # --------------------------------------------------------------------------- light view
    def light_camera(self, light, time: float = 0.0, size=(512, 512), fov_y: float | None = None,
                     jitter=None, fit_time: float | None = None, view: Camera | None = None) -> Camera:
        """The camera a light's depth map is rendered with (see :meth:`light_depth_map`)."""
        hgt, wid = size
        b = self.scene.bounds(float(time) if fit_time is None else float(fit_time))
        centre = 0.5 * (b[0] + b[1])
        radius = max(0.5 * float(np.linalg.norm(b[1] - b[0])), 1e-12)
        if isinstance(light, DirectionalLight):
            fwd = light.direction
            extent = 2.0 * radius * max(1.0, hgt / wid)
            if view is not None:
                centre, extent = _view_fit(view, b, fwd, hgt, wid)
            eye = centre - fwd * (2.0 * radius)
            pose = look_at(eye, centre, _up_for(fwd))
            cam = Camera.orthographic_from_extent(extent, wid, hgt, pose)
            return cam if jitter is None else cam.with_jitter(_light_jitter(jitter))
        if isinstance(light, SpotLight):
            eye, fwd = light.position, light.direction
            fov = 2.0 * light.cone_angle
        elif isinstance(light, RectLight):
            eye, fwd, fov = light.centre, light.normal, LIGHT_MAP_MAX_FOV
        elif isinstance(light, PointLight):
            eye = light.position
            to_c = centre - eye
            dist = float(np.linalg.norm(to_c))
            fwd = to_c / dist if dist > 0 else np.array([0.0, -1.0, 0.0])
            fov = min(math.degrees(2.0 * math.asin(radius / dist)), LIGHT_MAP_MAX_FOV) if dist > radius \
                else LIGHT_MAP_MAX_FOV
        else:
            raise SettingsError(f"light_depth_map: unknown light type {type(light).__name__}")
        fov = fov if fov_y is None else float(fov_y)
        pose = look_at(eye, eye + fwd, _up_for(fwd))
        cam = Camera.from_fov(fov, wid, hgt, pose)
        return cam if jitter is None else cam.with_jitter(_light_jitter(jitter))

    def light_depth_map(self, light, time: float = 0.0, size=(512, 512), fov_y: float | None = None,
                        jitter=None, fit_time: float | None = None):
        """Depth map seen from a light, for shadow mapping.

        Point light: perspective, looking at the centre of the scene bounds, with the field of
        view that just holds the bounding sphere (capped at ``LIGHT_MAP_MAX_FOV``: a point light
        inside the bounds sees only that cone). Spot light: perspective along its axis, field of
        view twice the cone angle. Rectangular light: perspective from its centre along its
        normal, ``LIGHT_MAP_MAX_FOV``. Directional light: orthographic along the light
        direction, framing the bounding sphere. ``fov_y`` (degrees) overrides the perspective
        field of view. The bounds are the scene's at ``fit_time`` (default ``time``).

        ``jitter``: ``(2,)`` sub-texel offset of the map's projection, texels in ``[-0.5, 0.5]``
        (texel ``(i, k)`` then holds the depth seen through ``(k + 0.5, i + 0.5) + jitter``, as a
        camera's jitter does; ``tctorch.techniques.shadows.map_jitter(frame)`` gives the per-frame
        Halton(2, 3) offsets); None: unjittered. Moving objects are at their pose at ``time``.

        Returns:
            ``(depth, camera)``: depth ``(1, 1, H, W)`` float32 view z of the nearest surface
            (``+inf`` where no geometry), and the ``tctorch.Camera`` (batch 1, with the jitter).
        """
        if len(size) != 2 or min(int(size[0]), int(size[1])) <= 0:
            raise SettingsError(f"light_depth_map: size must be (H, W) > 0, got {size}")
        depth, cam, _ = self._light_depth(light, time, (int(size[0]), int(size[1])), fov_y, jitter, fit_time)
        return depth, cam

    def _moved_slots(self, time: float, since: float | None) -> list[int]:
        """Slots of the moving objects whose pose at ``time`` differs from that at ``since`` (None: all)."""
        out = []
        for k, sl in enumerate(self._slots):
            if sl.object_index < 0:
                continue
            if since is None or not np.array_equal(self.scene.world_from_object(sl.object_index, float(time)),
                                                   self.scene.world_from_object(sl.object_index, float(since))):
                out.append(k)
        return out

    def _light_depth(self, light, time, size, fov_y, jitter, fit_time, moved_since=None, view=None):
        """``(depth, camera, dynamic)``: :meth:`light_depth_map` and its ``(1, 1, H, W)`` bool mask of
        the texels whose nearest surface belongs to an object that moved since ``moved_since``."""
        cam = self.light_camera(light, time, size, fov_y, jitter, fit_time, view)
        t, slot, *_ = self._trace_np(self._camera_rays(cam), float(time))
        depth = np.where(slot >= 0, t, np.float32(np.inf))
        dynamic = np.isin(slot, np.asarray(self._moved_slots(time, moved_since), np.int32))
        shape = (1, 1, cam.height, cam.width)
        return torch.from_numpy(depth).reshape(shape), cam, torch.from_numpy(dynamic).reshape(shape)

    def _pose_signature(self, time: float) -> bytes:
        """The poses of every moving object at ``time`` (equal bytes: nothing moved between two times)."""
        return b"".join(np.ascontiguousarray(self.scene.world_from_object(i, float(time))).tobytes()
                        for i in self.scene.moving_objects)

    def shadow_map(self, light, time: float = 0.0, size=1024, jitter=(0.0, 0.0), fit_time: float | None = 0.0,
                   fov_y: float | None = None, moved_since: float | None = None, view: Camera | None = None):
        """A light's depth map as a ``tctorch.techniques.shadows.ShadowMap`` (batch 1), cached.

        The map's ``dynamic`` mask marks the texels whose nearest surface belongs to an object
        that moved between ``moved_since`` (the previous frame's time) and ``time`` (None: every
        object with a motion counts), for the moving-occluder test of ``PixelCorrectShadows``.

        Directional light: orthographic, framing the bounding sphere of the scene's bounds at
        ``fit_time`` (default 0: one light view for the whole sequence, so successive maps compare
        texel for texel; ``None`` follows the bounds at ``time``). Geometry that moves out of that
        sphere is outside the map (unoccluded). ``view`` (a perspective ``tctorch.Camera``, batch
        1) fits a directional map to what that camera sees instead: the part of the bounding
        scene's bounds inside the camera's frustum (the light-plane box of the segments inside the
        bounds of ``VIEW_FIT_RAYS^2`` rays over the image, with a margin), its size rounded up to a
        quarter-octave step of the sphere's and its centre to whole texels, so a slowly moving
        camera keeps one light view for several frames (a new view makes ``PixelCorrectShadows``
        drop its history); the depth range stays the sphere's, so every occluder in the scene
        still casts. Spot light: perspective along its axis, field of view twice its cone angle
        (or ``fov_y``), its cone kept for the test. Point lights need a
        cube map: SettingsError here, :meth:`cube_shadow_maps` renders one; rectangular lights
        are area lights (``data_gen.reference.area_shadow``).

        Args:
            light: a :class:`DirectionalLight` or :class:`SpotLight` of the scene.
            time: scene time, seconds (places the moving objects).
            size: texels, an int (square) or ``(H, W)``.
            jitter: ``(2,)`` sub-texel offset of the projection, texels (:meth:`light_depth_map`).
            fit_time, fov_y, moved_since, view: as above (``view`` only for a directional light).

        Maps are cached per (light, size, jitter, fit, the moving objects' poses at ``time``):
        a map is rendered again only if something in the scene moved (or for a new jitter or
        size); the cache holds at most ``shadow_map_cache_bytes`` of depth (an attribute, default
        ``SHADOW_MAP_CACHE_BYTES``; least recently used maps go first). ``shadow_map_renders``
        counts the maps rendered.
        """
        if isinstance(light, PointLight):
            raise SettingsError("shadow_map: a PointLight needs a cube map of six faces: use Renderer.cube_shadow_maps "
                                "(tctorch.techniques.shadows.point_light_visibility tests it)")
        if not isinstance(light, (DirectionalLight, SpotLight)):
            raise SettingsError(f"shadow_map: expected a DirectionalLight or SpotLight, got {type(light).__name__}")
        hw = _map_size(size)
        jit = _light_jitter(jitter)
        fit = None if fit_time is None else float(fit_time)
        kind, cone = ("spot", float(light.cone_angle)) if isinstance(light, SpotLight) else ("directional", None)
        if view is not None:
            if kind != "directional":
                raise SettingsError("shadow_map: view= fits a directional light's map; a spot light's follows its cone")
            if not isinstance(view, Camera) or len(view) != 1 or view.orthographic:
                raise SettingsError("shadow_map: view must be one perspective tctorch.Camera")
        return self._cached_map(light, time, hw, jit, fit, fov_y, moved_since, kind, cone, view)

    def cube_shadow_maps(self, light, time: float = 0.0, size=1024, jitter=(0.0, 0.0),
                         moved_since: float | None = None):
        """A point light's cube map: six perspective :class:`ShadowMap` faces (kind ``"spot"``, no cone), cached.

        Faces ``+x, -x, +y, -y, +z, -z`` (world axes), each a square ``size`` x ``size`` map from the
        light's position with a 90 degree field of view plus one texel each side (so that a face
        jittered by up to half a texel still covers its quarter of the directions: the faces
        overlap by about two texels, and ``point_light_visibility`` lets the face of a point's
        dominant axis decide it). Each face is rendered
        with the same sub-texel ``jitter`` and cached like :meth:`shadow_map` (per light, face,
        size, jitter, the moving objects' poses); ``moved_since`` as there. Test them with
        ``tctorch.techniques.shadows.point_light_visibility`` (or ``shadow_test`` on the list: one
        channel per face, each 0 outside its face).

        Args:
            light: a :class:`PointLight`.
            time: scene time, seconds; size: texels per face side, an int; jitter: ``(2,)`` texels.
        Returns:
            a tuple of six ``ShadowMap`` (batch 1).
        """
        if not isinstance(light, PointLight):
            raise SettingsError(f"cube_shadow_maps: expected a PointLight, got {type(light).__name__}")
        if not isinstance(size, (int, np.integer)) or isinstance(size, bool):
            raise SettingsError(f"cube_shadow_maps: size must be an int > 0 (square faces), got {size!r}")
        hw = _map_size(size)
        jit = _light_jitter(jitter)
        fov = math.degrees(2.0 * math.atan(1.0 + 2.0 / hw[0]))  # 45 degrees lands one texel inside the edge
        faces = []
        for axis in range(3):
            for sign in (1.0, -1.0):
                d = np.zeros(3)
                d[axis] = sign
                # a spot light along the face's axis with the face's 90 degree view; the map keeps no cone
                face = SpotLight(tuple(light.position), tuple(d), cone_angle=45.0)
                faces.append(self._cached_map(face, time, hw, jit, None, fov, moved_since, "spot", None))
        return tuple(faces)

    def _cached_map(self, light, time, hw, jit, fit, fov_y, moved_since, kind, cone, view=None):
        """The cached ``ShadowMap`` of :meth:`shadow_map` and :meth:`cube_shadow_maps` (their notes)."""
        # the map depends on the time only through the poses (they also decide the bounds a fit follows)
        since = None if moved_since is None else float(moved_since)
        fitted = None if view is None else (view.width, view.height, view.intrinsics.numpy().tobytes(),
                                            view.view_from_world.numpy().tobytes())
        key = (type(light).__name__, _light_key(light), hw, tuple(jit.tolist()), fov_y, fit, kind, cone, fitted,
               self._pose_signature(time), None if since is None else tuple(self._moved_slots(time, since)))
        cache = self._shadow_maps
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        depth, cam, dynamic = self._light_depth(light, time, hw, fov_y, jit, fit, since, view)
        sm = ShadowMap(depth, cam, kind, cone, dynamic)
        self.shadow_map_renders += 1
        cache[key] = sm
        total = sum(v.depth.numel() * v.depth.element_size() for v in cache.values())
        while total > self.shadow_map_cache_bytes and len(cache) > 1:
            _, old = cache.popitem(last=False)
            total -= old.depth.numel() * old.depth.element_size()
        return sm

    def area_light_map(self, rect_light: RectLight, uv=(0.5, 0.5), time: float = 0.0, size=512,
                       cone_angle: float = AREA_MAP_CONE, moved_since: float | None = None):
        """The shadow map of one point of a rectangular light, for soft shadows (``tctorch.techniques.soft_shadows``).

        A perspective ``"spot"`` map (:meth:`shadow_map` of a :class:`SpotLight`, cached alike) with
        its eye at ``rect_light.points(uv)`` looking along the light's normal, field of view twice
        ``cone_angle`` degrees (in (0, 90)); ``uv`` in [0, 1]^2 (``soft_shadows.light_sample(frame)``
        for frame ``frame``); ``time``, ``size``, ``moved_since`` as :meth:`shadow_map`.
        """
        if not isinstance(rect_light, RectLight):
            raise SettingsError(f"area_light_map: expected a RectLight, got {type(rect_light).__name__}")
        uv = np.asarray(uv, dtype=np.float64).reshape(-1)
        if uv.size != 2 or not np.all(np.isfinite(uv)) or uv.min() < 0.0 or uv.max() > 1.0:
            raise SettingsError(f"area_light_map: uv must be 2 numbers in [0, 1], got {uv.tolist()}")
        spot = SpotLight(tuple(rect_light.points(uv)), tuple(rect_light.normal), cone_angle=cone_angle)
        return self.shadow_map(spot, time, size, moved_since=moved_since)


def _view_fit(view: Camera, bounds, fwd: np.ndarray, hgt: int, wid: int):
    """``(centre (3,), extent_y)`` of a directional map fitted to what ``view`` sees of the scene's box
    ``bounds`` (:meth:`Renderer.shadow_map`'s notes), world units."""
    lo_b, hi_b = (np.asarray(v, np.float64) for v in bounds)
    centre = 0.5 * (lo_b + hi_b)
    radius = max(0.5 * float(np.linalg.norm(hi_b - lo_b)), 1e-12)
    eye = view.position[0].numpy()
    w, h = view.width, view.height
    g = np.linspace(0.0, 1.0, VIEW_FIT_RAYS)
    xy = torch.tensor(np.stack(np.meshgrid(g * w, g * h), -1).reshape(1, -1, 2))
    wfv = view.world_from_view[0].numpy()
    d = view.pixel_to_view(xy, torch.ones(1, xy.shape[1], dtype=torch.float64))[0].numpy() @ wfv[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # each ray's segment inside the scene's box (slabs; t >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (lo_b - eye) * inv, (hi_b - eye) * inv
    ta, tb = np.nan_to_num(ta, nan=-np.inf), np.nan_to_num(tb, nan=np.inf)
    t0 = np.maximum(np.minimum(ta, tb).max(1), 0.0)
    t1 = np.maximum(ta, tb).min(1)
    ok = t1 > t0
    pts = np.concatenate([eye + t0[ok, None] * d[ok], eye + t1[ok, None] * d[ok]])
    rot = look_at(centre - fwd * (2.0 * radius), centre, _up_for(fwd)).numpy()[:3, :3]  # the light's axes
    light_xy = (pts - centre) @ rot[:2].T
    lo = np.maximum(light_xy.min(0), -radius) if len(pts) else np.zeros(2)
    hi = np.minimum(light_xy.max(0), radius) if len(pts) else np.zeros(2)
    full = 2.0 * radius * max(1.0, hgt / wid)
    if len(pts) == 0 or not bool((hi > lo).all()):  # the camera sees nothing of the sphere: the whole sphere
        return centre, full
    # the box's corners fall between the sampled rays, and the centre is rounded to a texel: a margin
    need = max(hi[1] - lo[1], (hi[0] - lo[0]) * hgt / wid) * (1.0 + VIEW_FIT_MARGIN) + 2.0 * full / hgt
    steps = math.floor(4.0 * math.log2(full / max(need, 1e-12 * full)))  # quarter octaves below the sphere's size
    extent = full * 2.0 ** (-max(steps, 0) / 4.0)
    texel = extent / hgt
    mid = np.round(0.5 * (lo + hi) / texel) * texel  # whole texels from the sphere's centre
    return centre + mid @ rot[:2], extent


def _map_size(size) -> tuple[int, int]:
    """A map's ``(H, W)`` from an int (square) or a pair of ints > 0."""
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        hw = (size, size)
    elif isinstance(size, (tuple, list)):
        hw = tuple(size)
    else:
        raise SettingsError(f"shadow_map: size must be an int or (H, W) of ints > 0, got {size!r}")
    if len(hw) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in hw) \
            or min(hw) <= 0:
        raise SettingsError(f"shadow_map: size must be an int or (H, W) of ints > 0, got {size!r}")
    return int(hw[0]), int(hw[1])


def _light_jitter(jitter) -> torch.Tensor:
    """A light map's ``(2,)`` float64 jitter in texels, validated (finite, in [-0.5, 0.5])."""
    j = torch.as_tensor(jitter, dtype=torch.float64).reshape(-1)
    if j.numel() != 2 or not bool(torch.isfinite(j).all()) or float(j.abs().max()) > 0.5:
        raise SettingsError(f"light map jitter: expected 2 finite texel offsets in [-0.5, 0.5], got {jitter!r}")
    return j


def _light_key(light) -> tuple:
    """A hashable value of a light's fields (lights are mutable dataclasses holding arrays)."""
    return tuple((f.name, np.asarray(getattr(light, f.name), dtype=np.float64).tobytes()) for f in fields(light))


def _up_for(fwd: np.ndarray) -> tuple[float, float, float]:
    """A world up vector not parallel to ``fwd`` (y-up unless looking along y)."""
    return (0.0, 1.0, 0.0) if abs(float(fwd[1])) < 0.99 else (0.0, 0.0, 1.0)


def render_sequence(scene: Scene, frames: int, width: int, height: int, jitter: bool = False, start: int = 0,
                    renderer: Renderer | None = None, threads: int = 2, dtype: torch.dtype = torch.float32):
    """Render frames ``start .. start + frames - 1``: yields ``(frame_index, Camera, GBuffer)``.

    Each frame is rendered with ``prev`` / ``next`` at frames ``k - 1`` / ``k + 1`` (also outside
    the range, so frame ``start`` has real backward motion). ``jitter`` uses
    ``tctorch.core.camera.halton_jitter(k)`` for frame ``k`` (stored in the returned camera). One
    :class:`Renderer` is built (or ``renderer`` reused) for the whole sequence.
    """
    if not isinstance(frames, int) or frames < 0:
        raise SettingsError(f"render_sequence: frames must be an int >= 0, got {frames!r}")
    r = renderer if renderer is not None else Renderer(scene, threads=threads)

    def cam(k):
        return scene.camera(k, width, height, halton_jitter(k) if jitter else (0.0, 0.0))

    for k in range(start, start + frames):
        c = cam(k)
        gb = r.render(c, scene.time(k), prev=(cam(k - 1), scene.time(k - 1)),
                      next=(cam(k + 1), scene.time(k + 1)), dtype=dtype)
        yield k, c, gb
