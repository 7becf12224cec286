"""Scenes from files: scene descriptions (TOML / JSON) and plain mesh or scene files trimesh loads.

:func:`load_scene` builds a :class:`data_gen.scene.Scene` from

* a **scene description** (``.toml`` read with :mod:`tomllib`, or ``.json``): objects with a
  mesh file or a built-in shape, a base colour, a placement (``position``, ``rotation``,
  ``scale``) and rigid keyframe animation in the placed frame (``world_from_object(t) =
  placement @ keyframes(t)``: without a placement the keyframes are world poses);
  lights; a camera path (keyframes or an orbit). ``examples/scene.toml`` shows every key; the
  schema is :data:`TOP_KEYS`, :data:`OBJECT_KEYS`, :data:`SHAPES`, :data:`KEYFRAME_KEYS`,
  :data:`LIGHT_TYPES` and :data:`CAMERA_KEYS`. Mesh paths are relative to the description file.
* a **plain mesh or scene file** (:data:`MESH_SUFFIXES`: glTF / GLB, OBJ, PLY, STL, OFF): one
  static object per mesh node, with the node's transform baked into its vertices and its base
  colour (glTF ``baseColorFactor``, an OBJ material's diffuse colour, or the mean vertex / face
  colour) as albedo; the file's camera when it has one (glTF), else :func:`default_camera` (an
  orbit about the scene's bounds); :func:`default_lights` (a sun; trimesh reads no lights from
  files).

World space is y-up, units as in the files; colours are linear RGB in [0, 1] (glTF's
convention; 8-bit colours are divided by 255, not decoded from sRGB). Every error is a
:class:`SceneFileError` whose message starts with the file and the key it is about
(``scene.toml: objects[1].mesh: ...``): a missing mesh file, an unknown key, a NaN/Inf vertex,
a mesh of zero area, a value of the wrong type or range.

:func:`scene_file_digest` hashes a file and every file it references, so a dataset made from a
scene file is regenerated when the file or one of its meshes changes
(:func:`data_gen.dataset.plan`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os

import numpy as np
import tomllib
import trimesh

from tctorch.core.errors import SettingsError

from .scene import (
    DEFAULT_FPS,
    CameraPath,
    DirectionalLight,
    Keyframes,
    PointLight,
    RectLight,
    Scene,
    SceneObject,
    SpotLight,
    rigid_transform,
)

DESCRIPTION_SUFFIXES = (".toml", ".json")  # scene descriptions
MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")  # mesh / scene files read with trimesh
DEFAULT_ALBEDO = (0.8, 0.8, 0.8)  # albedo of an object whose file and description give no colour
DEFAULT_SUN_DIRECTION = (-0.4, -1.0, -0.3)  # the default sun: from above, slightly from the side (as orbit's)
DEFAULT_SUN_INTENSITY = 3.0  # its irradiance (as orbit's sun)
DEFAULT_ORBIT_DISTANCE = 2.5  # default camera orbit radius, in bounding-sphere radii: the whole scene in a 45 deg view
DEFAULT_ORBIT_HEIGHT = 0.8  # default camera height above the bounds' centre, in bounding-sphere radii
DEFAULT_ORBIT_SPEED = 0.25  # rad/s of the default orbit (one turn in ~25 s)
DEFAULT_FOV = 45.0  # degrees, vertical
MIN_BOUNDING_RADIUS = 1e-3  # world units: floor of the default orbit's scale (a scene of one tiny object)
HASH_CHUNK = 1 << 20  # bytes read at a time when hashing referenced files

TOP_KEYS = ("name", "fps", "objects", "lights", "camera")
SHAPE_PARAMS = ("size", "radius", "height", "sections", "subdivisions", "major_radius", "minor_radius")
OBJECT_KEYS = ("name", "mesh", "shape", "albedo", "position", "rotation", "scale", "keyframes", "loop", *SHAPE_PARAMS)
MAX_SPHERE_SUBDIVISIONS = 7  # icosphere level 7: 327,680 triangles; more is a typo, not a sphere
# built-in shape -> {parameter: default}; the shapes are centred on the origin (plane: y = 0, facing +y)
SHAPES = {
    "box": {"size": (1.0, 1.0, 1.0)},
    "sphere": {"radius": 1.0, "subdivisions": 3},
    "cylinder": {"radius": 0.5, "height": 1.0, "sections": 32},
    "capsule": {"radius": 0.5, "height": 1.0},
    "torus": {"major_radius": 1.0, "minor_radius": 0.25, "sections": 32},
    "plane": {"size": (10.0, 10.0)},
}
KEYFRAME_KEYS = ("time", "position", "rotation", "scale")
ROTATION_KEYS = ("axis", "degrees")
# light "type" -> the fields of its data_gen.scene class
LIGHT_TYPES = {
    "directional": (DirectionalLight, ("direction", "intensity")),
    "point": (PointLight, ("position", "intensity")),
    "spot": (SpotLight, ("position", "direction", "cone_angle", "intensity")),
    "rect": (RectLight, ("corner", "edge_u", "edge_v", "intensity", "two_sided")),
}
CAMERA_KEYS = ("eye", "target", "up", "fov_y", "loop", "orbit")
ORBIT_KEYS = ("centre", "radius", "height", "speed", "phase")


class SceneFileError(SettingsError):
    """A scene file is unreadable or holds a missing, unknown or bad key (message: file, key, what)."""


# ------------------------------------------------------------------------------------ paths
def is_scene_path(text: str) -> bool:
    """True if ``text`` names a scene file by its suffix (:data:`DESCRIPTION_SUFFIXES`, :data:`MESH_SUFFIXES`).

    >>> is_scene_path("examples/scene.toml"), is_scene_path("orbit")
    (True, False)
    """
    return isinstance(text, str) and text.lower().endswith(DESCRIPTION_SUFFIXES + MESH_SUFFIXES)


def scene_label(path: str) -> str:
    """The name a scene file's outputs are filed under: its stem (``examples/scene.toml`` -> ``scene``)."""
    stem = os.path.splitext(os.path.basename(path))[0]
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in stem) or "scene"


def referenced_files(path: str) -> list[str]:
    """``path`` and every file it references (a description's meshes, a ``.gltf``'s buffers and images).

    Absolute paths, in a fixed order (the file, then as referenced). Raises :class:`SceneFileError`
    if ``path`` is unreadable.
    """
    path = os.path.abspath(path)
    out = [path]
    low = path.lower()
    if low.endswith(DESCRIPTION_SUFFIXES):
        for i, obj in enumerate(_read_description(path).get("objects") or []):
            if isinstance(obj, dict) and isinstance(obj.get("mesh"), str):
                mesh = _mesh_path(path, obj["mesh"], f"objects[{i}].mesh")
                out += [p for p in referenced_files(mesh) if p not in out]
    elif low.endswith(".gltf"):
        try:
            with open(path, encoding="utf-8") as f:
                header = json.load(f)
        except (OSError, ValueError) as e:
            raise SceneFileError(f"{path}: not a readable glTF file ({e})") from None
        for kind in ("buffers", "images"):
            for item in header.get(kind) or []:
                uri = item.get("uri") if isinstance(item, dict) else None
                if isinstance(uri, str) and not uri.startswith("data:"):
                    ref = os.path.join(os.path.dirname(path), uri)
                    if os.path.isfile(ref) and os.path.abspath(ref) not in out:
                        out.append(os.path.abspath(ref))
    elif low.endswith(".obj"):
        out += [p for p in _obj_materials(path) if p not in out]
    return out


def _obj_materials(path: str) -> list[str]:
    """The ``mtllib`` files an OBJ names (those that exist), absolute."""
    found = []
    try:
        with open(path, "rb") as f:
            for line in f:
                if line.startswith(b"mtllib"):
                    name = line[len(b"mtllib"):].strip().decode("utf-8", "replace")
                    ref = os.path.abspath(os.path.join(os.path.dirname(path), name))
                    if os.path.isfile(ref):
                        found.append(ref)
    except OSError as e:
        raise SceneFileError(f"{path}: cannot read ({e.strerror or e})") from None
    return found


def scene_file_digest(path: str) -> str:
    """Hex sha256 of a scene file and every file it references (:func:`referenced_files`).

    Covers the bytes of each file and its path relative to ``path``'s folder, so editing the
    description or any mesh it uses gives another digest; moving the whole folder does not.
    """
    files = referenced_files(path)
    root = os.path.dirname(files[0])
    h = hashlib.sha256()
    for p in files:
        h.update(os.path.relpath(p, root).replace(os.sep, "/").encode("utf-8") + b"\0")
        try:
            with open(p, "rb") as f:
                while chunk := f.read(HASH_CHUNK):
                    h.update(chunk)
        except OSError as e:
            raise SceneFileError(f"{p}: cannot read ({e.strerror or e})") from None
        h.update(b"\0")
    return h.hexdigest()


# ------------------------------------------------------------------------------------ values
def _where(file: str, key: str) -> str:
    return f"{file}: {key}" if key else file


def _known(table, allowed, file: str, key: str) -> dict:
    """``table`` as a dict after rejecting keys outside ``allowed``."""
    if not isinstance(table, dict):
        raise SceneFileError(f"{_where(file, key)}: expected a table of keys, got {type(table).__name__}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise SceneFileError(f"{_where(file, f'{key}.{unknown[0]}' if key else unknown[0])}: unknown key "
                             f"{unknown[0]!r}; known: {', '.join(allowed)}")
    return table


def _number(v, file: str, key: str, lo: float | None = None, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SceneFileError(f"{_where(file, key)}: expected a finite number, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise SceneFileError(f"{_where(file, key)}: expected a number {'>' if lo_open else '>='} {lo}, got {v!r}")
    return float(v)


def _int(v, file: str, key: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SceneFileError(f"{_where(file, key)}: expected an integer >= {lo}, got {v!r}")
    return v


def _vector(v, n: int, file: str, key: str, lo: float | None = None) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise SceneFileError(f"{_where(file, key)}: expected {n} numbers, got {v!r}")
    return tuple(_number(x, file, f"{key}[{i}]", lo) for i, x in enumerate(v))


def _colour(v, file: str, key: str) -> tuple[float, float, float]:
    c = _vector(v, 3, file, key, 0.0)
    if max(c) > 1.0:
        raise SceneFileError(f"{_where(file, key)}: expected linear RGB in [0, 1], got {list(v)}")
    return c


def _bool(v, file: str, key: str) -> bool:
    if not isinstance(v, bool):
        raise SceneFileError(f"{_where(file, key)}: expected true or false, got {v!r}")
    return v


def _string(v, file: str, key: str) -> str:
    if not isinstance(v, str) or not v:
        raise SceneFileError(f"{_where(file, key)}: expected a non-empty string, got {v!r}")
    return v


def _rotation(v, file: str, key: str) -> tuple[tuple[float, float, float], float]:
    """``{axis = [x, y, z], degrees = a}`` -> (unit axis, radians)."""
    t = _known(v, ROTATION_KEYS, file, key)
    for k in ROTATION_KEYS:
        if k not in t:
            raise SceneFileError(f"{_where(file, f'{key}.{k}')}: missing (a rotation is {{axis, degrees}})")
    axis = np.asarray(_vector(t["axis"], 3, file, f"{key}.axis"))
    if not np.linalg.norm(axis) > 0:
        raise SceneFileError(f"{_where(file, f'{key}.axis')}: expected a non-zero axis, got {t['axis']}")
    return tuple(axis / np.linalg.norm(axis)), math.radians(_number(t["degrees"], file, f"{key}.degrees"))


# ------------------------------------------------------------------------------------ meshes
def _mesh_path(file: str, ref: str, key: str) -> str:
    path = os.path.join(os.path.dirname(os.path.abspath(file)), ref)
    if not os.path.isfile(path):
        raise SceneFileError(f"{_where(file, key)}: mesh file {ref!r} not found (looked for {path})")
    if not ref.lower().endswith(MESH_SUFFIXES):
        raise SceneFileError(f"{_where(file, key)}: {ref!r} is not a mesh file trimesh reads here "
                             f"({', '.join(MESH_SUFFIXES)})")
    return path


def _base_colour(geom: trimesh.Trimesh) -> tuple[float, float, float] | None:
    """A mesh's base colour from its visual (linear RGB in [0, 1]), or None if it has none."""
    visual = geom.visual
    material = getattr(visual, "material", None)
    if material is not None:
        factor = getattr(material, "baseColorFactor", None)
        if factor is None and hasattr(material, "diffuse"):
            factor = material.diffuse
        if factor is not None:
            c = np.asarray(factor, dtype=np.float64)[:3]
            return tuple(float(x) for x in (c / 255.0 if np.asarray(factor).dtype == np.uint8 else c))
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.defined:
        kind = visual.kind
        colours = visual.vertex_colors if kind == "vertex" else visual.face_colors
        c = np.asarray(colours, dtype=np.float64)[:, :3].mean(0) / 255.0
        return tuple(float(x) for x in c)
    return None


def _check_mesh(mesh: trimesh.Trimesh, file: str, key: str) -> None:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(mesh.faces) == 0:
        raise SceneFileError(f"{_where(file, key)}: the mesh has no triangles")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise SceneFileError(f"{_where(file, key)}: {int(bad.sum())} vertices with NaN/Inf coordinates "
                             f"(first: vertex {int(np.argmax(bad))})")
    if not float(mesh.area) > 0:
        raise SceneFileError(f"{_where(file, key)}: the mesh has zero area ({len(mesh.faces)} degenerate triangles)")


def load_meshes(path: str, key: str = "", where: str | None = None) -> list[tuple[str, trimesh.Trimesh, tuple | None]]:
    """The triangle meshes of a file trimesh loads, node transforms baked in.

    Args:
        path: a mesh or scene file (:data:`MESH_SUFFIXES`).
        key: the description key that named it, for messages (``objects[2].mesh``).
        where: the file named in messages (default ``path``).
    Returns:
        ``[(node name, trimesh.Trimesh in the file's world frame, base colour or None)]``, one per
        mesh node, in the file's node order.
    """
    return _load_file(path, key, where)[0]


def _load_file(path: str, key: str, where: str | None):
    """:func:`load_meshes` and the ``trimesh.Scene`` they came from (its camera, if any)."""
    where = path if where is None else where
    try:
        loaded = trimesh.load_scene(path, process=False)
    except Exception as e:  # trimesh raises many kinds for a malformed file
        raise SceneFileError(f"{_where(where, key)}: trimesh cannot read {path} ({type(e).__name__}: {e})") from None
    out = []
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh):
            continue  # point clouds and paths have no surface to ray-cast
        mesh = trimesh.Trimesh(np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces),
                               process=False)
        label = f"{key}({node})" if key else f"node {node!r}"
        _check_mesh(mesh, where, label)
        if not np.allclose(transform, np.eye(4)):
            if not np.all(np.isfinite(transform)):
                raise SceneFileError(f"{_where(where, label)}: the node transform has NaN/Inf")
            mesh.apply_transform(transform)
        out.append((str(node), mesh, _base_colour(geom)))
    if not out:
        raise SceneFileError(f"{_where(where, key)}: {path} holds no triangle mesh")
    return out, loaded


def _shape_mesh(shape: str, obj: dict, file: str, key: str) -> trimesh.Trimesh:
    if shape not in SHAPES:
        raise SceneFileError(f"{_where(file, f'{key}.shape')}: unknown shape {shape!r}; known: {', '.join(SHAPES)}")
    params = dict(SHAPES[shape])
    extra = sorted(k for k in obj if k in SHAPE_PARAMS and k not in params)
    if extra:
        raise SceneFileError(f"{_where(file, f'{key}.{extra[0]}')}: not a parameter of shape {shape!r}; "
                             f"it takes {', '.join(params)}")
    for k, default in params.items():
        if k in obj:
            v = obj[k]
            if isinstance(default, tuple):
                params[k] = _vector(v, len(default), file, f"{key}.{k}", 0.0)
                if min(params[k]) <= 0:
                    raise SceneFileError(f"{_where(file, f'{key}.{k}')}: expected sizes > 0, got {v}")
            elif isinstance(default, int):
                params[k] = _int(v, file, f"{key}.{k}", 1 if k == "subdivisions" else 3)
                if k == "subdivisions" and v > MAX_SPHERE_SUBDIVISIONS:
                    raise SceneFileError(f"{_where(file, f'{key}.{k}')}: expected <= {MAX_SPHERE_SUBDIVISIONS}, "
                                         f"got {v}")
            else:
                params[k] = _number(v, file, f"{key}.{k}", 0.0, lo_open=True)
    if shape == "box":
        return trimesh.creation.box(params["size"])
    if shape == "sphere":
        return trimesh.creation.icosphere(subdivisions=params["subdivisions"], radius=params["radius"])
    if shape == "cylinder":
        return trimesh.creation.cylinder(radius=params["radius"], height=params["height"],
                                         sections=params["sections"])
    if shape == "capsule":
        return trimesh.creation.capsule(height=params["height"], radius=params["radius"], count=[24, 24])
    if shape == "torus":
        if params["minor_radius"] >= params["major_radius"]:
            raise SceneFileError(f"{_where(file, f'{key}.minor_radius')}: expected < major_radius "
                                 f"{params['major_radius']}, got {params['minor_radius']}")
        return trimesh.creation.torus(params["major_radius"], params["minor_radius"],
                                      major_sections=2 * params["sections"], minor_sections=params["sections"])
    sx, sz = params["size"]
    v = np.array([[-sx / 2, 0.0, sz / 2], [sx / 2, 0.0, sz / 2], [sx / 2, 0.0, -sz / 2], [-sx / 2, 0.0, -sz / 2]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


# ------------------------------------------------------------------------------------ motion
def _quaternion(axis, angle: float) -> np.ndarray:
    s = math.sin(angle / 2.0)
    return np.array([math.cos(angle / 2.0), axis[0] * s, axis[1] * s, axis[2] * s])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_pow(q: np.ndarray, w: float) -> np.ndarray:
    """``q ** w`` of a unit quaternion (the rotation by ``w`` times its angle; any real ``w``)."""
    angle = 2.0 * math.atan2(float(np.linalg.norm(q[1:])), float(q[0]))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return _quaternion(q[1:] / np.linalg.norm(q[1:]), w * angle)


def _matrix(q: np.ndarray, position, scale: float) -> np.ndarray:
    angle = 2.0 * math.atan2(float(np.linalg.norm(q[1:])), float(q[0]))
    axis = q[1:] / np.linalg.norm(q[1:]) if angle > 1e-12 else (0.0, 1.0, 0.0)
    return rigid_transform(position, axis=axis, angle=angle, scale=scale)


class KeyframeMotion:
    """Rigid keyframe animation: ``t -> (4, 4)`` float64 ``world_from_object``.

    Positions are interpolated linearly and rotations along the shortest arc (slerp), both
    extrapolated past the ends at the end segments' rates (so motion at frames just outside the
    keys stays continuous, as :class:`data_gen.scene.Keyframes`); the uniform scale is
    interpolated linearly and held past the ends (it must stay > 0). With ``loop`` the time is
    wrapped into ``[first, last)`` key time (periodic; smooth when the last key equals the first).

    Args:
        keys: ``[(time s, position (3,), quaternion (w, x, y, z), scale > 0)]``, times distinct.
        loop: wrap time.
    """

    def __init__(self, keys, loop: bool = False):
        keys = sorted(keys, key=lambda k: k[0])
        self.times = np.array([k[0] for k in keys], dtype=np.float64)
        self.position = Keyframes([(k[0], k[1]) for k in keys])
        self.quats = [np.asarray(k[2], dtype=np.float64) for k in keys]
        for i in range(1, len(self.quats)):  # shortest arc: q and -q are one rotation
            if float(self.quats[i] @ self.quats[i - 1]) < 0:
                self.quats[i] = -self.quats[i]
        self.scales = np.array([k[3] for k in keys], dtype=np.float64)
        self.loop = loop and len(keys) > 1

    def __call__(self, t: float) -> np.ndarray:
        ts = self.times
        if self.loop:
            t = ts[0] + (t - ts[0]) % (ts[-1] - ts[0])
        if len(ts) == 1:
            return _matrix(self.quats[0], self.position(t), float(self.scales[0]))
        i = int(np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2))
        w = (t - ts[i]) / (ts[i + 1] - ts[i])
        q0, q1 = self.quats[i], self.quats[i + 1]
        rel = _quat_mul(np.array([q0[0], -q0[1], -q0[2], -q0[3]]), q1)
        q = _quat_mul(q0, _quat_pow(rel, w))
        scale = float(np.interp(t, ts, self.scales))
        return _matrix(q / np.linalg.norm(q), self.position(t), scale)


class _Placed:
    """``t -> placement @ motion(t)``: keyframes in the object's own frame, then its placement."""

    def __init__(self, placement: np.ndarray, motion):
        self.placement, self.motion = placement, motion

    def __call__(self, t: float) -> np.ndarray:
        return self.placement @ self.motion(t)


def _keyframes(value, file: str, key: str, loop: bool) -> KeyframeMotion:
    if not isinstance(value, list) or not value:
        raise SceneFileError(f"{_where(file, key)}: expected a list of keyframe tables, got {value!r}")
    keys = []
    for i, k in enumerate(value):
        kk = f"{key}[{i}]"
        k = _known(k, KEYFRAME_KEYS, file, kk)
        if "time" not in k:
            raise SceneFileError(f"{_where(file, f'{kk}.time')}: missing (seconds)")
        t = _number(k["time"], file, f"{kk}.time")
        p = _vector(k.get("position", (0.0, 0.0, 0.0)), 3, file, f"{kk}.position")
        axis, angle = _rotation(k["rotation"], file, f"{kk}.rotation") if "rotation" in k else ((0.0, 1.0, 0.0), 0.0)
        s = _number(k.get("scale", 1.0), file, f"{kk}.scale", 0.0, lo_open=True)
        keys.append((t, p, _quaternion(axis, angle), s))
    times = sorted(k[0] for k in keys)
    if len(set(times)) != len(times):
        raise SceneFileError(f"{_where(file, key)}: keyframe times must be distinct, got {times}")
    return KeyframeMotion(keys, loop)


# ------------------------------------------------------------------------------------ camera
def default_camera(bounds: np.ndarray, fov_y: float = DEFAULT_FOV) -> CameraPath:
    """An orbit about the centre of ``bounds`` (``(2, 3)`` world AABB) that keeps the scene in view.

    Radius :data:`DEFAULT_ORBIT_DISTANCE` bounding-sphere radii, height
    :data:`DEFAULT_ORBIT_HEIGHT` radii above the centre, :data:`DEFAULT_ORBIT_SPEED` rad/s.
    """
    return _orbit(*_orbit_about(bounds), DEFAULT_ORBIT_SPEED, 0.0, fov_y)


def _orbit_about(bounds: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(centre, radius, height) of the default orbit about a ``(2, 3)`` world AABB."""
    r = max(0.5 * float(np.linalg.norm(bounds[1] - bounds[0])), MIN_BOUNDING_RADIUS)
    return 0.5 * (bounds[0] + bounds[1]), DEFAULT_ORBIT_DISTANCE * r, DEFAULT_ORBIT_HEIGHT * r


def _orbit(centre, radius: float, height: float, speed: float, phase: float, fov_y: float,
           up=(0.0, 1.0, 0.0)) -> CameraPath:
    c = np.asarray(centre, dtype=np.float64)

    def eye(t):
        a = speed * t + phase
        return c + np.array([radius * math.cos(a), height, radius * math.sin(a)])

    return CameraPath(eye=eye, target=tuple(c), up=tuple(up), fov_y=fov_y)


def default_lights() -> list:
    """The sun of a scene without lights: :data:`DEFAULT_SUN_DIRECTION`, :data:`DEFAULT_SUN_INTENSITY`."""
    return [DirectionalLight(DEFAULT_SUN_DIRECTION, DEFAULT_SUN_INTENSITY)]


def _track(value, file: str, key: str, loop: bool):
    """A constant ``[x, y, z]`` or keyframes ``[[time, [x, y, z]], ...]`` -> a CameraPath track."""
    if isinstance(value, list) and len(value) == 3 and all(not isinstance(x, list) for x in value):
        return _vector(value, 3, file, key)
    if not isinstance(value, list) or not value:
        raise SceneFileError(f"{_where(file, key)}: expected [x, y, z] or [[time, [x, y, z]], ...], got {value!r}")
    keys = []
    for i, k in enumerate(value):
        if not isinstance(k, list) or len(k) != 2:
            raise SceneFileError(f"{_where(file, f'{key}[{i}]')}: expected [time, [x, y, z]], got {k!r}")
        keys.append((_number(k[0], file, f"{key}[{i}][0]"), _vector(k[1], 3, file, f"{key}[{i}][1]")))
    times = [k[0] for k in keys]
    if len(set(times)) != len(times):
        raise SceneFileError(f"{_where(file, key)}: keyframe times must be distinct, got {times}")
    track = Keyframes(keys)
    if not loop or len(keys) < 2:
        return track
    t0, t1 = min(times), max(times)
    return lambda t: track(t0 + (t - t0) % (t1 - t0))


def _camera(value, file: str, bounds: np.ndarray) -> CameraPath:
    c = _known(value, CAMERA_KEYS, file, "camera")
    fov = _number(c.get("fov_y", DEFAULT_FOV), file, "camera.fov_y", 0.0, lo_open=True)
    if not fov < 180:
        raise SceneFileError(f"{file}: camera.fov_y: expected < 180 degrees, got {fov}")
    loop = _bool(c.get("loop", False), file, "camera.loop")
    up = _vector(c.get("up", [0.0, 1.0, 0.0]), 3, file, "camera.up")
    if "orbit" in c:
        if "eye" in c or "target" in c:
            raise SceneFileError(f"{file}: camera.orbit: give either eye and target or orbit (with its centre), "
                                 f"not both")
        o = _known(c["orbit"], ORBIT_KEYS, file, "camera.orbit")
        centre0, radius0, height0 = _orbit_about(bounds)
        centre = _vector(o["centre"], 3, file, "camera.orbit.centre") if "centre" in o else centre0
        radius = _number(o.get("radius", radius0), file, "camera.orbit.radius", 0.0, lo_open=True)
        height = _number(o.get("height", height0), file, "camera.orbit.height")
        speed = _number(o.get("speed", DEFAULT_ORBIT_SPEED), file, "camera.orbit.speed")
        phase = math.radians(_number(o.get("phase", 0.0), file, "camera.orbit.phase"))
        path = _wrap(lambda: _orbit(centre, radius, height, speed, phase, fov, up), file, "camera.up")
    elif "eye" in c:
        eye = _track(c["eye"], file, "camera.eye", loop)
        target = _track(c.get("target", [0.0, 0.0, 0.0]), file, "camera.target", loop)
        path = _wrap(lambda: CameraPath(eye=eye, target=target, up=up, fov_y=fov), file, "camera")
    elif "target" in c:
        raise SceneFileError(f"{file}: camera.eye: missing (a camera with a target needs an eye; or give orbit)")
    else:
        path = _wrap(lambda: _orbit(*_orbit_about(bounds), DEFAULT_ORBIT_SPEED, 0.0, fov, up), file, "camera.up")
    # a degenerate pose (eye at the target, up along the view) fails here, not at the first frame
    _wrap(lambda: path.view_from_world(0.0), file, "camera")
    return path


def _wrap(build, file: str, key: str):
    """Run ``build()``; a :class:`SettingsError` from the scene classes gets the file and key in front."""
    try:
        return build()
    except SceneFileError:
        raise
    except (SettingsError, ValueError) as e:
        raise SceneFileError(f"{_where(file, key)}: {e}") from None


# ------------------------------------------------------------------------------------ scenes
def _read_description(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise SceneFileError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8")) if path.lower().endswith(".toml") else json.loads(raw)
    except (tomllib.TOMLDecodeError, ValueError) as e:
        kind = "TOML" if path.lower().endswith(".toml") else "JSON"
        raise SceneFileError(f"{path}: not valid {kind} ({e})") from None
    return _known(data, TOP_KEYS, path, "")


def _objects(data: dict, file: str) -> list[SceneObject]:
    objs = data.get("objects")
    if not isinstance(objs, list) or not objs:
        raise SceneFileError(f"{file}: objects: expected a non-empty list of object tables")
    out = []
    for i, obj in enumerate(objs):
        key = f"objects[{i}]"
        obj = _known(obj, OBJECT_KEYS, file, key)
        name = _string(obj.get("name", f"object{i}"), file, f"{key}.name")
        if ("mesh" in obj) == ("shape" in obj):
            raise SceneFileError(f"{file}: {key}: give exactly one of mesh (a file) or shape "
                                 f"({', '.join(SHAPES)})")
        if "mesh" in obj:
            extra = sorted(k for k in obj if k in SHAPE_PARAMS)
            if extra:
                raise SceneFileError(f"{file}: {key}.{extra[0]}: a shape parameter, but the object has a mesh")
            ref = _string(obj["mesh"], file, f"{key}.mesh")
            parts = load_meshes(_mesh_path(file, ref, f"{key}.mesh"), f"{key}.mesh", where=file)
        else:
            shape = _string(obj["shape"], file, f"{key}.shape")
            parts = [(shape, _shape_mesh(shape, obj, file, key), None)]
        albedo = _colour(obj["albedo"], file, f"{key}.albedo") if "albedo" in obj else None
        place = None
        if any(k in obj for k in ("position", "rotation", "scale")):
            axis, angle = _rotation(obj["rotation"], file, f"{key}.rotation") if "rotation" in obj \
                else ((0.0, 1.0, 0.0), 0.0)
            place = rigid_transform(_vector(obj.get("position", [0.0, 0.0, 0.0]), 3, file, f"{key}.position"),
                                    axis=axis, angle=angle,
                                    scale=_number(obj.get("scale", 1.0), file, f"{key}.scale", 0.0, lo_open=True))
        loop = _bool(obj.get("loop", False), file, f"{key}.loop")
        motion = _keyframes(obj["keyframes"], file, f"{key}.keyframes", loop) if "keyframes" in obj else None
        if motion is not None and place is not None:  # keyframes move the object in its placed frame
            motion = _Placed(place, motion)
        if motion is not None:
            _wrap(lambda m=motion: m(0.0), file, f"{key}.keyframes")
        for node, mesh, colour in parts:
            if place is not None and motion is None:
                mesh.apply_transform(place)
            label = name if len(parts) == 1 else f"{name}/{node}"
            a = albedo or colour or DEFAULT_ALBEDO
            out.append(_wrap(lambda m=mesh, a=a, label=label, mo=motion: SceneObject(label, m, a, mo), file,
                             f"{key}.albedo"))
    return out


def _lights(data: dict, file: str) -> list:
    if "lights" not in data:
        return default_lights()
    lights = data["lights"]
    if not isinstance(lights, list):
        raise SceneFileError(f"{file}: lights: expected a list of light tables, got {lights!r}")
    out = []
    for i, li in enumerate(lights):
        key = f"lights[{i}]"
        if not isinstance(li, dict) or "type" not in li:
            raise SceneFileError(f"{file}: {key}.type: missing; one of {', '.join(LIGHT_TYPES)}")
        kind = li["type"]
        if kind not in LIGHT_TYPES:
            raise SceneFileError(f"{file}: {key}.type: unknown light type {kind!r}; known: {', '.join(LIGHT_TYPES)}")
        cls, names = LIGHT_TYPES[kind]
        _known(li, ("type", *names), file, key)
        kw = {}
        for k in names:
            if k not in li:
                continue
            v = li[k]
            if k == "two_sided":
                kw[k] = _bool(v, file, f"{key}.{k}")
            elif k == "intensity":
                kw[k] = _number(v, file, f"{key}.{k}", 0.0) if not isinstance(v, list) \
                    else _vector(v, 3, file, f"{key}.{k}", 0.0)
            elif k == "cone_angle":
                kw[k] = _number(v, file, f"{key}.{k}")
            else:
                kw[k] = _vector(v, 3, file, f"{key}.{k}")
        missing = [k for k in names if k not in kw and k not in ("intensity", "two_sided", "cone_angle")]
        if missing:
            raise SceneFileError(f"{file}: {key}.{missing[0]}: missing (a {kind} light needs {', '.join(names)})")
        out.append(_wrap(lambda cls=cls, kw=kw: cls(**kw), file, key))
    return out


def _file_camera(loaded: trimesh.Scene) -> CameraPath | None:
    """The static camera a scene file carries (glTF: ``cameras``), or None."""
    if not loaded.has_camera:
        return None
    m = np.asarray(loaded.camera_transform, dtype=np.float64)  # glTF / OpenGL camera: looks down -z, y up
    eye = m[:3, 3]
    return CameraPath(eye=tuple(eye), target=tuple(eye - m[:3, 2]), up=tuple(m[:3, 1]),
                      fov_y=float(loaded.camera.fov[1]))


def load_scene(path: str) -> Scene:
    """The :class:`~data_gen.scene.Scene` of a scene description or a plain mesh / scene file.

    Args:
        path: a ``.toml`` / ``.json`` description or a file of :data:`MESH_SUFFIXES`.
    Returns:
        the scene, named :func:`scene_label` of ``path`` unless the description names it.
    Raises:
        SceneFileError: naming the file and the key (see the module docstring).
    """
    if not isinstance(path, str) or not is_scene_path(path):
        raise SceneFileError(f"{path!r}: not a scene file (expected {', '.join(DESCRIPTION_SUFFIXES + MESH_SUFFIXES)})")
    if not os.path.isfile(path):
        raise SceneFileError(f"{path}: scene file not found")
    if path.lower().endswith(MESH_SUFFIXES):
        parts, loaded = _load_file(path, "", None)
        objects = [SceneObject(name, mesh, colour or DEFAULT_ALBEDO) for name, mesh, colour in parts]
        camera = _wrap(lambda: _file_camera(loaded), path, "camera")  # a degenerate file camera names the file
        scene = Scene(objects, CameraPath(eye=(1.0, 1.0, 1.0)), default_lights(), name=scene_label(path))
        scene.camera_path = camera or default_camera(scene.bounds())
        return scene
    data = _read_description(path)
    name = _string(data.get("name", scene_label(path)), path, "name")
    fps = _number(data.get("fps", DEFAULT_FPS), path, "fps", 0.0, lo_open=True)
    objects = _objects(data, path)
    lights = _lights(data, path)
    scene = Scene(objects, CameraPath(eye=(1.0, 1.0, 1.0)), lights, fps=fps, name=name)
    scene.camera_path = _camera(data.get("camera", {}), path, scene.bounds())
    return scene


__all__ = [
    "DESCRIPTION_SUFFIXES", "MESH_SUFFIXES", "DEFAULT_ALBEDO", "DEFAULT_SUN_DIRECTION", "DEFAULT_SUN_INTENSITY",
    "DEFAULT_ORBIT_DISTANCE", "DEFAULT_ORBIT_HEIGHT", "DEFAULT_ORBIT_SPEED", "DEFAULT_FOV",
    "MIN_BOUNDING_RADIUS", "HASH_CHUNK", "TOP_KEYS",
    "OBJECT_KEYS", "SHAPE_PARAMS", "MAX_SPHERE_SUBDIVISIONS", "SHAPES", "KEYFRAME_KEYS", "ROTATION_KEYS",
    "LIGHT_TYPES", "CAMERA_KEYS", "ORBIT_KEYS",
    "SceneFileError", "is_scene_path", "scene_label", "referenced_files", "scene_file_digest", "load_meshes",
    "KeyframeMotion", "default_camera", "default_lights", "load_scene",
]
