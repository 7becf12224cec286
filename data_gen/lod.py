"""Level-of-detail chains of scene meshes, LOD selection per frame, and a renderer that traces a chosen level.

* :func:`lod_chain`: a :class:`LodChain` of simplified versions of a mesh, made with trimesh's
  quadric decimation (``Trimesh.simplify_quadric_decimation``, backed by the ``fast-simplification``
  package), each level decimated from the one before. Chains are cached on disk
  (:func:`lod_cache_dir`: ``$TCTORCH_LOD_CACHE``, else ``~/.cache/tctorch/lod``; one ``.npz`` per
  chain, keyed by a hash of the mesh, the counts and the library version), since decimating the
  1.3 M-triangle sculpture takes seconds.
* :class:`LodScene`: a :class:`~data_gen.scene.Scene` whose objects may carry chains, with the
  projected sizes at which each switches (:func:`switch_sizes`).
* :class:`LodRenderer`: one :class:`~data_gen.raycast.Renderer` holding every level of every chained
  object as its own Embree scene (built once); ``render(..., levels=...)`` traces the chosen level
  of each object (the others are hidden for that render) and reports object ids of the original
  scene, so the levels of one object share its id (and its object coordinates: every level keeps
  the rest frame).
* :func:`plan`: per frame and object, the level and the transition parameter ``t`` from the
  projected size (:func:`tctorch.techniques.lod.select_lod`), and the levels of the two buffers of
  the dissolve and of the hard switch.

Running the methods through a sequence and measuring them is :mod:`data_gen.lod_run` (kept apart:
it needs the metrics, which the dataset's code closure does not include).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from tctorch import Camera, GBuffer
from tctorch.core.checks import check_int, check_range
from tctorch.core.errors import SettingsError
from tctorch.techniques.lod import DEFAULT_BAND, hard_levels, select_lod

from .raycast import Renderer
from .scene import Scene, SceneObject

__all__ = ["LOD_CACHE_ENV", "TRIANGLE_TOLERANCE", "MIN_TRIANGLES", "PIXELS_PER_TRIANGLE", "decimate", "LodChain",
           "lod_cache_dir", "lod_chain", "switch_sizes", "LodScene", "LodRenderer", "projected_radius", "LodPlan",
           "plan"]

LOD_CACHE_ENV = "TCTORCH_LOD_CACHE"  # directory of cached chains; "" or "0" switches the cache off
TRIANGLE_TOLERANCE = 0.05  # relative triangle-count error a decimated level may have before it is refused
MIN_TRIANGLES = 4  # the fewest triangles a level may ask for (a tetrahedron)
PIXELS_PER_TRIANGLE = 2.0  # default switch rule (switch_sizes): level k + 1 takes over once the projected
#                            disc has fewer than this many pixels per triangle of it (coarse levels stay
#                            visibly different there, which is what a LOD transition must hide)


def decimate(mesh: trimesh.Trimesh, triangles: int) -> trimesh.Trimesh:
    """``mesh`` simplified to ``triangles`` faces by quadric decimation (``fast-simplification``).

    Raises :class:`SettingsError` if ``triangles`` is not in ``[MIN_TRIANGLES, len(mesh.faces))`` or
    the result misses the count by more than :data:`TRIANGLE_TOLERANCE`.
    """
    n = len(mesh.faces)
    check_int(triangles, "triangles", MIN_TRIANGLES)
    if triangles >= n:
        raise SettingsError(f"triangles: a decimated level needs fewer than the mesh's {n} triangles, got {triangles}")
    out = mesh.simplify_quadric_decimation(face_count=int(triangles))
    got = len(out.faces)
    if abs(got - triangles) > TRIANGLE_TOLERANCE * triangles:
        raise SettingsError(f"decimate: asked for {triangles} triangles, the decimation gave {got}")
    return trimesh.Trimesh(np.asarray(out.vertices, np.float64), np.asarray(out.faces, np.int64), process=False)


@dataclass(frozen=True)
class LodChain:
    """Levels of detail of one mesh, finest first (level 0 is the object's own mesh), in its rest frame."""

    meshes: tuple

    def __post_init__(self):
        m = tuple(self.meshes)
        if not m:
            raise SettingsError("LodChain: expected at least one level, got none")
        for i, x in enumerate(m):
            if not isinstance(x, trimesh.Trimesh):
                raise SettingsError(f"LodChain level {i}: expected a trimesh.Trimesh, got {type(x).__name__}")
            if len(x.faces) == 0:
                raise SettingsError(f"LodChain level {i}: the mesh has zero triangles")
        object.__setattr__(self, "meshes", m)

    @property
    def levels(self) -> int:
        return len(self.meshes)

    @property
    def triangles(self) -> tuple[int, ...]:
        return tuple(len(x.faces) for x in self.meshes)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """``(centre (3,), radius)`` float64 rest-frame sphere about level 0's box centre holding every level."""
        b = np.asarray(self.meshes[0].bounds, np.float64)
        c = 0.5 * (b[0] + b[1])
        r = max(float(np.sqrt(((np.asarray(x.vertices) - c) ** 2).sum(1).max())) for x in self.meshes)
        return c, r


def lod_cache_dir() -> Path | None:
    """Where chains are cached: ``$TCTORCH_LOD_CACHE`` (``""``/``"0"``: no cache), else ``~/.cache/tctorch/lod``."""
    v = os.environ.get(LOD_CACHE_ENV)
    if v is None:
        return Path.home() / ".cache" / "tctorch" / "lod"
    return None if v in ("", "0") else Path(v)


def _chain_key(mesh: trimesh.Trimesh, triangles: tuple[int, ...]) -> str:
    import fast_simplification  # the decimator's version is part of the key

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    h.update(repr((triangles, getattr(fast_simplification, "__version__", "?"), trimesh.__version__)).encode())
    return h.hexdigest()[:32]


def lod_chain(mesh: trimesh.Trimesh, triangles, cache: bool = True) -> LodChain:
    """``mesh`` and its decimations to ``triangles`` (strictly decreasing counts below the mesh's).

    Each level is decimated from the previous one; ``cache`` reads/writes :func:`lod_cache_dir`
    (atomically: a partial file is never read).
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SettingsError("lod_chain: expected a trimesh.Trimesh with at least one triangle")
    counts = tuple(check_int(n, f"triangles[{i}]", MIN_TRIANGLES) for i, n in enumerate(triangles))
    prev = len(mesh.faces)
    for n in counts:
        if n >= prev:
            raise SettingsError(f"triangles: expected strictly decreasing counts below {len(mesh.faces)}, got {counts}")
        prev = n
    folder = lod_cache_dir() if cache else None
    path = None if folder is None else folder / f"{_chain_key(mesh, counts)}.npz"
    if path is not None and path.exists():
        with np.load(path) as z:
            levels = [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"], process=False) for i in range(len(counts))]
        return LodChain((mesh, *levels))
    levels, src = [], mesh
    for n in counts:
        src = decimate(src, n)
        levels.append(src)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        arrays = {}
        for i, x in enumerate(levels):
            arrays[f"v{i}"] = np.asarray(x.vertices, np.float64)
            arrays[f"f{i}"] = np.asarray(x.faces, np.int64)
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    return LodChain((mesh, *levels))


def switch_sizes(chain: LodChain, pixels_per_triangle: float = PIXELS_PER_TRIANGLE) -> tuple[float, ...]:
    """Projected bounding-sphere radii (pixels) at which level ``k`` gives way to ``k + 1``.

    Level ``k + 1`` takes over when the object's projected disc ``pi r^2`` covers fewer than
    ``pixels_per_triangle`` pixels per triangle of level ``k + 1``:
    ``s_k = sqrt(pixels_per_triangle * triangles[k + 1] / pi)``.
    """
    p = check_range(pixels_per_triangle, "pixels_per_triangle", 0.0, lo_open=True)
    return tuple(math.sqrt(p * n / math.pi) for n in chain.triangles[1:])


def _still(t: float) -> np.ndarray:
    """The identity motion that gives a static chained object a slot of its own (so it can be hidden)."""
    return np.eye(4)


@dataclass
class LodScene:
    """A scene whose objects may carry level-of-detail chains.

    Fields:
        scene: the :class:`~data_gen.scene.Scene` (its objects' meshes are level 0).
        chains: ``{object index: LodChain}``; each chain's level 0 must be that object's mesh.
        switches: ``{object index: sizes}`` (:func:`tctorch.techniques.lod.select_lod`); default
            :func:`switch_sizes` of each chain.
        band: relative half-width of the transition bands.
    """

    scene: Scene
    chains: dict
    switches: dict | None = None
    band: float = DEFAULT_BAND

    def __post_init__(self):
        if not isinstance(self.scene, Scene):
            raise SettingsError(f"LodScene: expected a Scene, got {type(self.scene).__name__}")
        n = len(self.scene.objects)
        for i, c in self.chains.items():
            if not isinstance(i, int) or not 0 <= i < n:
                raise SettingsError(f"LodScene.chains: object index {i!r} not in [0, {n})")
            if not isinstance(c, LodChain):
                raise SettingsError(f"LodScene.chains[{i}]: expected a LodChain, got {type(c).__name__}")
            if c.levels < 2:
                raise SettingsError(f"LodScene.chains[{i}]: an object in a LOD chain needs at least 2 levels, "
                                    f"got {c.levels}")
            if c.meshes[0] is not self.scene.objects[i].mesh:
                raise SettingsError(f"LodScene.chains[{i}]: level 0 must be the object's own mesh")
        sw = {} if self.switches is None else dict(self.switches)
        for i, c in self.chains.items():
            s = tuple(float(x) for x in sw.get(i, switch_sizes(c)))
            if len(s) != c.levels - 1:
                raise SettingsError(f"LodScene.switches[{i}]: expected {c.levels - 1} sizes, got {len(s)}")
            select_lod(torch.ones(1, dtype=torch.float64), s, self.band)  # validates order and band overlap
            sw[i] = s
        self.switches = sw

    def levels(self, i: int) -> int:
        """Number of levels of object ``i`` (1 without a chain)."""
        return self.chains[i].levels if i in self.chains else 1


class LodRenderer:
    """Renders a :class:`LodScene` with a chosen level per object (module notes).

    Args:
        lod_scene: the scene and its chains.
        threads, robust, native: as :class:`~data_gen.raycast.Renderer`.

    Attributes:
        renderer: the underlying Renderer (one Embree scene per level of each chained object).
        rays_traced: camera rays traced so far (one per pixel and render).
    """

    def __init__(self, lod_scene: LodScene, threads: int = 2, robust: bool = False, native: bool | None = None):
        if not isinstance(lod_scene, LodScene):
            raise SettingsError(f"LodRenderer: expected a LodScene, got {type(lod_scene).__name__}")
        self.lod_scene = lod_scene
        sc = lod_scene.scene
        objs, owner, slot = [], [], {}
        for i, o in enumerate(sc.objects):
            if i not in lod_scene.chains:
                slot[(i, 0)] = len(objs)
                objs.append(o)
                owner.append(i)
                continue
            for k, m in enumerate(lod_scene.chains[i].meshes):
                slot[(i, k)] = len(objs)
                objs.append(SceneObject(f"{o.name}@lod{k}", m, o.albedo, o.motion or _still))
                owner.append(i)
        self.expanded = Scene(objs, sc.camera_path, sc.lights, sc.fps, sc.name)
        self._slot = slot
        self._owner = torch.tensor(owner + [-1], dtype=torch.int32)  # expanded id -> scene id; -1 -> -1
        b = sc.bounds(0.0)
        self.renderer = Renderer(self.expanded, threads=threads, robust=robust, native=native,
                                 origin=0.5 * (b[0] + b[1]))
        self.rays_traced = 0

    def check_levels(self, levels) -> dict[int, int]:
        """``levels`` (``{object: level}`` or a sequence over all objects; missing: level 0) as a dict."""
        sc = self.lod_scene
        n = len(sc.scene.objects)
        if levels is None:
            return {}
        if not isinstance(levels, dict):
            levels = list(levels)
            if len(levels) != n:
                raise SettingsError(f"levels: expected {n} entries (one per object), got {len(levels)}")
            levels = dict(enumerate(levels))
        out = {}
        for i, k in levels.items():
            if not isinstance(i, int) or not 0 <= i < n:
                raise SettingsError(f"levels: object index {i!r} not in [0, {n})")
            out[i] = check_int(int(k) if isinstance(k, (np.integer, torch.Tensor)) else k, f"levels[{i}]", 0,
                               sc.levels(i) - 1)
        return out

    def render(self, camera: Camera, time: float, levels=None, prev=None, next=None, dtype=torch.float32,
               layers=None) -> GBuffer:
        """:meth:`data_gen.raycast.Renderer.render` with object ``i`` at level ``levels[i]``.

        ``object_id`` holds indices of ``lod_scene.scene.objects`` (every level of an object shares
        it); ``primitive_id`` is the triangle of the level traced.
        """
        lv = self.check_levels(levels)
        hidden = [s for (i, k), s in self._slot.items() if i in self.lod_scene.chains and k != lv.get(i, 0)]
        gb = self.renderer.render(camera, time, prev=prev, next=next, dtype=dtype, layers=layers, hidden=hidden)
        self.rays_traced += gb.hit.numel()
        if gb.object_id is None:
            return gb
        ids = gb.object_id.to(torch.int64)
        ids = torch.where(ids >= 0, ids, torch.full_like(ids, len(self._owner) - 1))
        return replace(gb, object_id=self._owner[ids].to(gb.object_id.dtype))


def projected_radius(lod_scene: LodScene, camera: Camera, time: float) -> torch.Tensor:
    """``(O,)`` float64 projected bounding-sphere radius of each object in pixels (``fy r / z``).

    ``z`` is the view depth of the sphere's centre; a centre within the radius of the eye plane or
    behind it gives ``+inf`` (the finest level). Objects without a chain use their mesh's sphere.
    """
    sc = lod_scene.scene
    fy = float(camera.intrinsics[0, 1, 1])
    v = camera.view_from_world[0].numpy()
    out = []
    for i, o in enumerate(sc.objects):
        chain = lod_scene.chains.get(i, LodChain((o.mesh,)))
        c, r = chain.bounding_sphere()
        m = sc.world_from_object(i, time)
        s = abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)
        cw = m[:3, :3] @ c + m[:3, 3]
        z = float(v[2, :3] @ cw + v[2, 3])
        out.append(math.inf if z <= r * s else fy * r * s / z)
    return torch.tensor(out, dtype=torch.float64)


@dataclass(frozen=True)
class LodPlan:
    """One frame's LOD state.

    Fields:
        level: ``(O,)`` int64 the finer level of each object's pair (its level when not in transition).
        t: ``(O,)`` float64 transition parameter in [0, 1) (0: no transition).
        fine, coarse: ``{object: level}`` of the dissolve's two buffers (``coarse`` = ``level + 1``
            where ``t > 0``).
        hard: ``{object: level}`` of the hard switch.
    """

    level: torch.Tensor
    t: torch.Tensor
    fine: dict
    coarse: dict
    hard: dict

    @property
    def in_transition(self) -> bool:
        return bool((self.t > 0).any())


def plan(lod_scene: LodScene, camera: Camera, time: float) -> LodPlan:
    """The :class:`LodPlan` of a frame: :func:`~tctorch.techniques.lod.select_lod` on :func:`projected_radius`."""
    size = projected_radius(lod_scene, camera, time)
    n = len(size)
    level = torch.zeros(n, dtype=torch.int64)
    t = torch.zeros(n, dtype=torch.float64)
    for i, sw in lod_scene.switches.items():
        lv, ti = select_lod(size[i:i + 1], sw, lod_scene.band)
        level[i], t[i] = lv[0], ti[0]
    hard = hard_levels(level, t)
    fine = {i: int(level[i]) for i in lod_scene.chains}
    coarse = {i: int(level[i]) + int(t[i] > 0) for i in lod_scene.chains}
    return LodPlan(level, t, fine, coarse, {i: int(hard[i]) for i in lod_scene.chains})
