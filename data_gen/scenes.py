"""Built-in procedural scenes, by name: ``get_scene(name, **kw)``.

World space is y-up; the ground (where there is one) is the plane y = 0. Every scene except
``static`` has a moving camera and at least one moving object. Motions are smooth functions of
time defined for every real ``t`` (so frames before 0 and after the end exist).

* ``orbit`` (default): sphere, box, torus, capsule and a thin pole of different sizes over a
  ground plane, most of them moving; the camera orbits; a directional sun and a rectangular
  area light.
* ``cornell``: a Cornell box (open at +z, toward the camera) with a tall static block and a
  short moving block, a rectangular area light under the ceiling; the camera sways.
* ``sculpture``: one displaced icosphere of 1.3 M triangles (``subdivisions=8``) with deep
  creases and pits, for ambient occlusion; a ground plane and a small orbiting occluder; a slow
  camera orbit. ``subdivisions`` makes it smaller for tests (5 -> 20 k triangles, still creased).
* ``static``: the ``orbit`` objects frozen at t = 0 and a fixed camera.
* ``lod_field``: five creased blobs (82 k triangles each) in a row at 2 to 16 units from a camera
  that dollies out and back along it; one blob spins. :func:`lod_field_lod` and
  :func:`sculpture_lod` give these scenes with level-of-detail chains (``data_gen.lod``).

:func:`cornell_light` (not in :data:`SCENE_NAMES`: nothing in it moves but the light and the
camera) is ``cornell`` with its short block frozen and its area light moving (the scene's
``light_motion``), for indirect light under a moving light.
"""

from __future__ import annotations

import functools
import inspect
import math

import numpy as np
import trimesh

from tctorch.core.checks import check_int, check_range
from tctorch.core.errors import SettingsError

from .scene import CameraPath, DirectionalLight, PointLight, RectLight, Scene, SceneObject, rigid_transform

SCULPTURE_SUBDIVISIONS = 8  # icosphere level: 20 * 4^8 = 1,310,720 triangles


def _quad(corner, edge_u, edge_v) -> trimesh.Trimesh:
    """A one-quad mesh (2 triangles) whose normal is ``edge_u x edge_v``."""
    c, a, b = (np.asarray(x, dtype=np.float64) for x in (corner, edge_u, edge_v))
    v = np.stack([c, c + a, c + a + b, c + b])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _ground(size: float = 24.0) -> trimesh.Trimesh:
    """A thin slab whose top face is y = 0 (a closed box, so it also works seen edge-on)."""
    m = trimesh.creation.box((size, 0.2, size))
    m.apply_translation((0.0, -0.1, 0.0))
    return m


@functools.lru_cache(maxsize=4)
def sculpture_mesh(subdivisions: int = SCULPTURE_SUBDIVISIONS) -> trimesh.Trimesh:
    """A creased, pitted blob: an icosphere displaced radially. Cached; do not modify the result.

    ``r(p) = 1 + 0.22 lobes - 0.38 creases - 0.28 pits`` for the unit direction ``p``:
    ``lobes`` a product of low-frequency sines (overall shape), ``creases`` a narrow Gaussian
    around the zero set of a gyroid-like sum of warped sines (deep grooves a few triangles
    wide at level 8), ``pits`` the cubed positive part of a high-frequency cosine product
    (cavities). Radius range about [0.35, 1.25], about the point (0, -min y, 0): the mesh rests
    on y = 0. Vectorised over the ``10 * 4**subdivisions + 2`` vertices.
    """
    check_int(subdivisions, "sculpture subdivisions", 1, 9)
    base = trimesh.creation.icosphere(subdivisions=subdivisions)
    p = np.asarray(base.vertices, dtype=np.float64)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    lobes = np.sin(3 * x + 1.0) * np.sin(3 * y + 2.0) * np.sin(3 * z + 0.5)
    g = np.sin(7 * x + 2 * np.sin(5 * y)) + np.sin(7 * y + 2 * np.sin(5 * z)) + np.sin(7 * z + 2 * np.sin(5 * x))
    creases = np.exp(-((g / 0.35) ** 2))
    pits = np.maximum(0.0, np.cos(11 * x) * np.cos(11 * y) * np.cos(11 * z)) ** 3
    r = 1.0 + 0.22 * lobes - 0.38 * creases - 0.28 * pits
    v = p * r[:, None]
    v[:, 1] -= v[:, 1].min()  # rest on the ground plane y = 0
    return trimesh.Trimesh(v, np.asarray(base.faces), process=False)


def _orbit_objects(frozen: bool) -> list[SceneObject]:
    w = 0.5  # rad/s of the sphere's circle

    def sphere_motion(t):
        return rigid_transform((3.0 * math.cos(w * t), 1.0 + 0.4 * abs(math.sin(2.0 * t)), 3.0 * math.sin(w * t)))

    def box_motion(t):
        return rigid_transform((-2.5, 0.6, 1.0), axis=(0, 1, 0), angle=0.8 * t)

    def torus_motion(t):
        return rigid_transform((0.5 * math.sin(0.7 * t), 1.4, -3.0), axis=(1, 0.3, 0), angle=1.1 * t)

    def pole_motion(t):
        return rigid_transform((1.5, 1.0, 2.5 + 0.8 * math.sin(1.3 * t)), axis=(0, 0, 1), angle=0.3 * math.sin(t))

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    box = trimesh.creation.box((1.2, 1.2, 1.2))
    torus = trimesh.creation.torus(0.8, 0.25, major_sections=48, minor_sections=24)
    capsule = trimesh.creation.capsule(height=1.6, radius=0.35, count=[24, 24])
    capsule.apply_transform(rigid_transform((3.0, 1.15, -1.5), axis=(1, 0, 0), angle=math.pi / 2))
    pole = trimesh.creation.cylinder(radius=0.03, height=2.0, sections=16)
    objs = [
        SceneObject("ground", _ground(), (0.6, 0.6, 0.6)),
        SceneObject("sphere", sphere, (0.8, 0.2, 0.2), sphere_motion),
        SceneObject("box", box, (0.2, 0.6, 0.8), box_motion),
        SceneObject("torus", torus, (0.9, 0.7, 0.2), torus_motion),
        SceneObject("capsule", capsule, (0.3, 0.8, 0.3)),
        SceneObject("pole", pole, (0.9, 0.9, 0.9), pole_motion),
    ]
    if frozen:
        out = []
        for o in objs:
            m = o.mesh.copy()
            if o.motion is not None:
                m.apply_transform(o.world_from_object(0.0))
            out.append(SceneObject(o.name, m, o.albedo))
        objs = out
    return objs


def _finite(value, name: str, lo: float | None = None, lo_open: bool = False) -> float:
    """A scene argument: a finite number (``lo`` a bound); else :class:`SettingsError` naming it."""
    v = check_range(value, name, lo, lo_open=lo_open)
    if not math.isfinite(v):
        raise SettingsError(f"{name}: expected a finite number, got {value!r}")
    return v


def _dolly_range(near, far, scene: str) -> tuple[float, float]:
    """``(near, far)`` of a dolly path: finite, ``0 < near < far``."""
    near = _finite(near, f"{scene} near", 0.0, lo_open=True)
    far = _finite(far, f"{scene} far", near, lo_open=True)
    return near, far


def orbit(radius: float = 9.0, speed: float = 0.25) -> Scene:
    """Several objects over a ground plane; the camera orbits at ``radius`` with ``speed`` rad/s."""
    radius, speed = _finite(radius, "orbit radius", 0.0, lo_open=True), _finite(speed, "orbit speed")
    path = CameraPath(eye=lambda t: np.array([radius * math.cos(speed * t + 0.6), 3.5,
                                              radius * math.sin(speed * t + 0.6)]),
                      target=(0.0, 0.8, 0.0), fov_y=45.0)
    lights = [DirectionalLight((-0.4, -1.0, -0.3), 3.0),
              RectLight((-1.0, 6.0, -1.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0), 5.0)]
    return Scene(_orbit_objects(False), path, lights, name="orbit")


def static() -> Scene:
    """The ``orbit`` objects at t = 0, a fixed camera: nothing moves."""
    path = CameraPath(eye=(7.5, 3.5, 5.0), target=(0.0, 0.8, 0.0), fov_y=45.0)
    lights = [DirectionalLight((-0.4, -1.0, -0.3), 3.0),
              RectLight((-1.0, 6.0, -1.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0), 5.0)]
    return Scene(_orbit_objects(True), path, lights, name="static")


def cornell() -> Scene:
    """A Cornell box 2 units wide, open toward +z, a moving short block, an area light."""
    white, red, green = (0.73, 0.73, 0.73), (0.63, 0.065, 0.05), (0.14, 0.45, 0.09)
    walls = [
        ("floor", _quad((-1, 0, 1), (2, 0, 0), (0, 0, -2)), white),
        ("ceiling", _quad((-1, 2, -1), (2, 0, 0), (0, 0, 2)), white),
        ("back", _quad((-1, 0, -1), (2, 0, 0), (0, 2, 0)), white),
        ("left", _quad((-1, 0, 1), (0, 0, -2), (0, 2, 0)), red),
        ("right", _quad((1, 0, -1), (0, 0, 2), (0, 2, 0)), green),
    ]
    objs = [SceneObject(n, m, a) for n, m, a in walls]
    tall = trimesh.creation.box((0.6, 1.2, 0.6))
    tall.apply_transform(rigid_transform((-0.35, 0.6, -0.3), axis=(0, 1, 0), angle=0.3))
    objs.append(SceneObject("tall_block", tall, white))

    def short_motion(t):
        return rigid_transform((0.35 + 0.15 * math.sin(0.8 * t), 0.3, 0.3), axis=(0, 1, 0), angle=-0.3 + 0.5 * t)

    objs.append(SceneObject("short_block", trimesh.creation.box((0.6, 0.6, 0.6)), white, short_motion))
    path = CameraPath(eye=lambda t: np.array([0.3 * math.sin(0.5 * t), 1.0 + 0.1 * math.sin(0.3 * t), 3.6]),
                      target=(0.0, 1.0, 0.0), fov_y=40.0)
    lights = [RectLight((-0.25, 1.99, -0.25), (0.5, 0.0, 0.0), (0.0, 0.0, 0.5), 15.0)]
    return Scene(objs, path, lights, name="cornell")


def sculpture(subdivisions: int = SCULPTURE_SUBDIVISIONS, speed: float = 0.1) -> Scene:
    """The creased sculpture on a ground plane, a small orbiting occluder, a slow camera orbit."""
    speed = _finite(speed, "sculpture speed")
    mesh = sculpture_mesh(subdivisions)
    lift = 0.5 * float(mesh.bounds[1, 1])

    def occluder_motion(t):
        a = 0.6 * t
        return rigid_transform((1.7 * math.cos(a), 0.7 + 0.2 * math.sin(1.7 * t), 1.7 * math.sin(a)))

    objs = [
        SceneObject("ground", _ground(12.0), (0.7, 0.7, 0.7)),
        SceneObject("sculpture", mesh, (0.8, 0.75, 0.7)),
        SceneObject("occluder", trimesh.creation.icosphere(subdivisions=3, radius=0.2), (0.3, 0.3, 0.8),
                    occluder_motion),
    ]
    path = CameraPath(eye=lambda t: np.array([3.6 * math.cos(speed * t), 2.0, 3.6 * math.sin(speed * t)]),
                      target=(0.0, lift, 0.0), fov_y=40.0)
    lights = [DirectionalLight((-0.5, -1.0, -0.2), 3.0), PointLight((2.0, 4.0, 2.0), 20.0)]
    return Scene(objs, path, lights, name="sculpture")


# ---- moving-light variant (benchmarks/ism.py: one-bounce indirect light under a moving light)
CORNELL_LIGHT_SPEED = 1.2  # rad/s of the light's sweep: about half a cycle over 60 frames at 24 fps


def cornell_light(speed: float = CORNELL_LIGHT_SPEED) -> Scene:
    """The ``cornell`` box with the short block frozen at t = 0 and the area light sweeping under the ceiling.

    The light (the ``cornell`` one at t = 0) moves along x by ``0.55 sin(speed t)`` and along z by
    ``0.3 sin(0.7 speed t)``; ``scene.lights_at(t)`` gives it, ``scene.lights`` holds it at t = 0.
    """
    speed = _finite(speed, "cornell_light speed")
    base = cornell()
    objs = []
    for o in base.objects:
        if o.motion is None:
            objs.append(o)
        else:
            m = o.mesh.copy()
            m.apply_transform(o.world_from_object(0.0))
            objs.append(SceneObject(o.name, m, o.albedo))
    rest = base.lights[0]

    def lights(t):
        dx, dz = 0.55 * math.sin(speed * t), 0.3 * math.sin(0.7 * speed * t)
        return [RectLight(rest.corner + np.array([dx, 0.0, dz]), rest.edge_u, rest.edge_v, rest.intensity)]

    return Scene(objs, base.camera_path, lights(0.0), name="cornell_light", light_motion=lights)


# ------------------------------------------------------------------ level-of-detail scenes (data_gen.lod)
SCULPTURE_LOD_FRACTIONS = (0.23, 0.046, 0.0092)  # levels 1-3 as fractions of level 0: 1.3 M -> 300 k, 60 k, 12 k
LOD_FIELD_SUBDIVISIONS = 6  # the field's blobs: 82 k triangles each
LOD_FIELD_FRACTIONS = (0.2, 0.04, 0.008)  # their levels: 16 k, 3.3 k, 655 triangles
LOD_DOLLY_PERIOD = 5.0  # s: one dolly out and back (120 frames at 24 fps)


def dolly_path(target, direction, near: float, far: float, period: float = LOD_DOLLY_PERIOD,
               height: float = 0.0, fov_y: float = 40.0) -> CameraPath:
    """A camera looking at ``target`` from ``target + d(t) * direction`` (+ ``height`` up), moving out and back.

    ``d(t) = near * (far / near) ** w(t)``, ``w`` a cosine ramp 0 -> 1 -> 0 over ``period`` seconds:
    the distance changes geometrically, so the projected size passes log-spaced LOD switches evenly.
    """
    c = np.asarray(target, np.float64)
    u = np.asarray(direction, np.float64)
    u = u / np.linalg.norm(u)
    ratio = far / near

    def eye(t):
        w = 0.5 - 0.5 * math.cos(2.0 * math.pi * t / period)
        return c + u * (near * ratio ** w) + np.array([0.0, height, 0.0])

    return CameraPath(eye=eye, target=tuple(c), fov_y=fov_y)


def sculpture_lod(subdivisions: int = SCULPTURE_SUBDIVISIONS, near: float = 2.2, far: float = 14.0, cache: bool = True):
    """``data_gen.lod.LodScene``: the sculpture with its chain (1.3 M, 300 k, 60 k, 12 k at level 8), the
    camera dollying from ``near`` to ``far`` and back; the ground and the occluder carry no chain."""
    from .lod import LodScene, lod_chain

    near, far = _dolly_range(near, far, "sculpture_lod")

    base = sculpture(subdivisions)
    mesh = base.objects[1].mesh
    n = len(mesh.faces)
    chain = lod_chain(mesh, [max(8, round(f * n)) for f in SCULPTURE_LOD_FRACTIONS], cache=cache)
    lift = 0.5 * float(mesh.bounds[1, 1])
    path = dolly_path((0.0, lift, 0.0), (0.55, 0.25, 0.8), near, far)
    return LodScene(Scene(base.objects, path, base.lights, name="sculpture_lod"), {1: chain})


def lod_field(near: float = 2.5, far: float = 12.0) -> Scene:
    """Five creased blobs along a row receding from the camera (2 to 16 units away), one of them
    spinning, over a ground plane; the camera dollies out and back along the row."""
    near, far = _dolly_range(near, far, "lod_field")
    blob = sculpture_mesh(LOD_FIELD_SUBDIVISIONS)
    objs = [SceneObject("ground", _ground(48.0), (0.6, 0.6, 0.6))]
    colours = [(0.8, 0.4, 0.3), (0.4, 0.7, 0.4), (0.3, 0.5, 0.8), (0.8, 0.75, 0.4), (0.7, 0.5, 0.8)]
    for k, (x, z) in enumerate([(-0.9, 2.0), (1.1, 0.0), (-1.3, -3.5), (1.6, -7.5), (-0.4, -12.0)]):
        if k == 2:
            def spin(t, x=x, z=z):
                return rigid_transform((x, 0.0, z), axis=(0, 1, 0), angle=0.4 * t)
            objs.append(SceneObject(f"blob{k}", blob, colours[k], spin))
        else:
            m = blob.copy()
            m.apply_translation((x, 0.0, z))
            objs.append(SceneObject(f"blob{k}", m, colours[k]))
    path = dolly_path((0.0, 1.0, 0.0), (0.15, 0.2, 1.0), near, far, fov_y=45.0)
    lights = [DirectionalLight((-0.4, -1.0, -0.3), 3.0), PointLight((2.0, 5.0, 4.0), 30.0)]
    return Scene(objs, path, lights, name="lod_field")


def lod_field_lod(cache: bool = True):
    """``data_gen.lod.LodScene``: :func:`lod_field` with a chain on every blob (82 k, 16 k, 3.3 k, 655)."""
    from .lod import LodChain, LodScene, lod_chain

    s = lod_field()
    rest = sculpture_mesh(LOD_FIELD_SUBDIVISIONS)
    n = len(rest.faces)
    levels = lod_chain(rest, [round(f * n) for f in LOD_FIELD_FRACTIONS], cache=cache).meshes[1:]
    chains = {}
    for i, o in enumerate(s.objects):
        if i == 0:
            continue
        shift = np.asarray(o.mesh.vertices[0]) - np.asarray(rest.vertices[0])  # the static copies were moved
        moved = []
        for m in levels:
            c = m.copy()
            if o.is_static:
                c.apply_translation(shift)
            moved.append(c)
        chains[i] = LodChain((o.mesh, *moved))
    return LodScene(s, chains)


_BUILDERS = {"orbit": orbit, "cornell": cornell, "sculpture": sculpture, "static": static, "lod_field": lod_field}
SCENE_NAMES = tuple(_BUILDERS)
DEFAULT_SCENE = "orbit"


def get_scene(name: str = DEFAULT_SCENE, **kw) -> Scene:
    """The built-in scene ``name`` (one of :data:`SCENE_NAMES`), with builder keywords ``kw``.

    A ``name`` that is not built in but ends like a scene file (``.toml``, ``.json``, ``.glb``,
    ``.obj``, ...: :func:`data_gen.scene_file.is_scene_path`) is loaded from that file
    (:func:`data_gen.scene_file.load_scene`; no keywords).

    >>> get_scene("cornell").name
    'cornell'
    """
    from .scene_file import is_scene_path, load_scene
    if name not in _BUILDERS and is_scene_path(name):
        if kw:
            raise SettingsError(f"scene {name!r}: a scene file takes no builder options, got {sorted(kw)}")
        return load_scene(name)
    try:
        build = _BUILDERS[name]
    except (KeyError, TypeError):
        raise SettingsError(f"unknown scene {name!r}; known: {', '.join(SCENE_NAMES)}, or a scene file "
                            f"(.toml, .json, .glb, .gltf, .obj, .ply, ...)") from None
    params = inspect.signature(build).parameters
    unknown = sorted(set(kw) - set(params))
    if unknown:
        raise SettingsError(f"scene {name!r}: unknown option(s) {unknown}; known: {sorted(params) or 'none'}")
    return build(**kw)


__all__ = ["get_scene", "SCENE_NAMES", "DEFAULT_SCENE", "sculpture_mesh", "orbit", "cornell", "sculpture",
           "static", "SCULPTURE_SUBDIVISIONS", "cornell_light", "CORNELL_LIGHT_SPEED",
           "SCULPTURE_LOD_FRACTIONS", "LOD_FIELD_SUBDIVISIONS",
           "LOD_FIELD_FRACTIONS", "LOD_DOLLY_PERIOD", "dolly_path", "sculpture_lod", "lod_field", "lod_field_lod"]
