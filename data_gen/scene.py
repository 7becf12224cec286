"""Scenes: meshes with rigid animation, lights, a camera path, and the frame clock.

Conventions (docs/ARCHITECTURE.md): world space is y-up (trimesh's and :func:`tctorch.look_at`'s default);
matrices are ``a_from_b``, ``(4, 4)`` float64, acting on column vectors. Time ``t`` is in
seconds; frame ``k`` is at ``t = k / fps``. Every motion callable must accept any real ``t``,
including times just outside the rendered range (a sequence renders frame 0 with the motion to
frame -1).

A :class:`SceneObject` whose ``motion`` is ``None`` is static and its mesh is already in world
space; otherwise ``motion(t)`` gives the rigid ``world_from_object`` (rotation, translation and
optionally a uniform scale) that places the rest-frame mesh at time ``t``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from tctorch import Camera, look_at
from tctorch.core.errors import SettingsError

RIGID_TOLERANCE = 1e-6  # relative deviation of R^T R from s^2 I accepted as a rigid (+uniform scale) transform
DEFAULT_FPS = 24.0  # film rate; frame k is at t = k / fps

Motion = Callable[[float], np.ndarray]


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise SettingsError(f"{name}: expected 3 numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SettingsError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def _rgb(x, name: str) -> np.ndarray:
    """A scalar or 3 numbers as a (3,) float64 linear RGB triple, each >= 0."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape == ():
        a = np.full(3, float(a))
    a = _vec3(a, name)
    if np.any(a < 0):
        raise SettingsError(f"{name}: expected values >= 0, got {a.tolist()}")
    return a


def _unit(x, name: str) -> np.ndarray:
    a = _vec3(x, name)
    n = np.linalg.norm(a)
    if not n > 0:
        raise SettingsError(f"{name}: expected a non-zero direction, got {a.tolist()}")
    return a / n


def check_rigid(m, name: str = "world_from_object") -> np.ndarray:
    """Return ``m`` as a ``(4, 4)`` float64 array, or raise unless it is finite and rigid.

    Rigid here means ``[[s R, t], [0, 0, 0, 1]]`` with ``R`` a rotation and ``s > 0`` a uniform
    scale (the renderer keeps ray parameters as world distances only for these).
    """
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4):
        raise SettingsError(f"{name}: expected a (4, 4) matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SettingsError(f"{name}: expected finite values, got {a.tolist()}")
    if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise SettingsError(f"{name}: expected last row [0, 0, 0, 1], got {a[3].tolist()}")
    r = a[:3, :3]
    rtr = r.T @ r
    s2 = float(np.trace(rtr)) / 3.0
    if not s2 > 0 or not np.allclose(rtr, s2 * np.eye(3), rtol=0, atol=RIGID_TOLERANCE * s2) \
            or np.linalg.det(r) <= 0:
        raise SettingsError(f"{name}: expected a rotation with uniform scale and translation, got {a.tolist()}")
    return a


# ---------------------------------------------------------------------------------------- objects
@dataclass
class SceneObject:
    """One mesh of a scene.

    Fields:
        name: a label for messages and exports.
        mesh: ``trimesh.Trimesh`` in its rest frame (world space when ``motion`` is None); any
            file trimesh loads or a procedural mesh. Not copied: do not modify it after use.
        albedo: linear RGB reflectance, 3 floats in [0, 1].
        motion: None for a static object, else ``t -> (4, 4)`` float64 ``world_from_object``
            (rigid, optionally uniformly scaled).
    """

    name: str
    mesh: trimesh.Trimesh
    albedo: Sequence[float] = (0.8, 0.8, 0.8)
    motion: Motion | None = None

    def __post_init__(self):
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise SettingsError(f"object {self.name!r}: mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}")
        v = np.asarray(self.mesh.vertices)
        f = np.asarray(self.mesh.faces)
        if len(f) == 0 or len(v) == 0:
            raise SettingsError(f"object {self.name!r}: mesh is empty ({len(v)} vertices, {len(f)} faces)")
        if not np.all(np.isfinite(v)):
            bad = int((~np.isfinite(v).all(axis=1)).sum())
            raise SettingsError(f"object {self.name!r}: mesh has {bad} vertices with NaN/Inf coordinates")
        if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
            raise SettingsError(f"object {self.name!r}: faces must be (F, 3) indices into {len(v)} vertices")
        a = np.asarray(self.albedo, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
            raise SettingsError(f"object {self.name!r}: albedo must be 3 floats in [0, 1], got {self.albedo!r}")
        self.albedo = tuple(float(x) for x in a)
        if self.motion is not None and not callable(self.motion):
            raise SettingsError(f"object {self.name!r}: motion must be None or a callable t -> (4, 4)")

    @property
    def is_static(self) -> bool:
        return self.motion is None

    def world_from_object(self, t: float) -> np.ndarray:
        """``(4, 4)`` float64 at time ``t`` (identity for a static object); checked rigid."""
        if self.motion is None:
            return np.eye(4)
        return check_rigid(self.motion(float(t)), f"object {self.name!r} motion({t})")


# ----------------------------------------------------------------------------------------- lights
@dataclass
class PointLight:
    """Isotropic point light.

    Fields:
        position: world position, 3 floats.
        intensity: radiant intensity, linear RGB (a scalar means grey), W/sr-like units.
    """

    position: Sequence[float]
    intensity: Sequence[float] | float = 1.0

    def __post_init__(self):
        self.position = _vec3(self.position, "PointLight.position")
        self.intensity = _rgb(self.intensity, "PointLight.intensity")


@dataclass
class SpotLight:
    """Point light restricted to a cone.

    Fields:
        position: world position, 3 floats.
        direction: axis of the cone, the way the light shines (normalised on construction).
        cone_angle: half angle of the cone in degrees, in (0, 90).
        intensity: radiant intensity on the axis, linear RGB.
    """

    position: Sequence[float]
    direction: Sequence[float]
    cone_angle: float = 30.0
    intensity: Sequence[float] | float = 1.0

    def __post_init__(self):
        self.position = _vec3(self.position, "SpotLight.position")
        self.direction = _unit(self.direction, "SpotLight.direction")
        if not 0.0 < float(self.cone_angle) < 90.0:
            raise SettingsError(f"SpotLight.cone_angle: expected in (0, 90) degrees, got {self.cone_angle}")
        self.cone_angle = float(self.cone_angle)
        self.intensity = _rgb(self.intensity, "SpotLight.intensity")


@dataclass
class DirectionalLight:
    """Light from infinitely far away (the sun).

    Fields:
        direction: the way the light travels (from the light toward the scene), normalised.
        intensity: irradiance on a surface facing the light, linear RGB.
    """

    direction: Sequence[float]
    intensity: Sequence[float] | float = 1.0

    def __post_init__(self):
        self.direction = _unit(self.direction, "DirectionalLight.direction")
        self.intensity = _rgb(self.intensity, "DirectionalLight.intensity")


@dataclass
class RectLight:
    """Rectangular area light: the parallelogram ``corner + a edge_u + b edge_v``, a, b in [0, 1].

    It emits from the side of its normal ``normalize(edge_u x edge_v)`` only, unless
    ``two_sided``.

    Fields:
        corner: world position of one corner, 3 floats.
        edge_u, edge_v: the two edges from ``corner``, world units (not parallel).
        intensity: emitted radiance, linear RGB.
        two_sided: emit from both faces.
    """

    corner: Sequence[float]
    edge_u: Sequence[float]
    edge_v: Sequence[float]
    intensity: Sequence[float] | float = 1.0
    two_sided: bool = False

    def __post_init__(self):
        self.corner = _vec3(self.corner, "RectLight.corner")
        self.edge_u = _vec3(self.edge_u, "RectLight.edge_u")
        self.edge_v = _vec3(self.edge_v, "RectLight.edge_v")
        if not np.linalg.norm(np.cross(self.edge_u, self.edge_v)) > 0:
            raise SettingsError("RectLight: edge_u and edge_v must span a parallelogram (not parallel/zero)")
        self.intensity = _rgb(self.intensity, "RectLight.intensity")

    @property
    def normal(self) -> np.ndarray:
        """``(3,)`` unit normal of the emitting side."""
        n = np.cross(self.edge_u, self.edge_v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.edge_u, self.edge_v)))

    @property
    def centre(self) -> np.ndarray:
        return self.corner + 0.5 * (self.edge_u + self.edge_v)

    def points(self, uv) -> np.ndarray:
        """World points ``(..., 3)`` for parameters ``uv`` ``(..., 2)`` in [0, 1]^2."""
        uv = np.asarray(uv, dtype=np.float64)
        return self.corner + uv[..., :1] * self.edge_u + uv[..., 1:2] * self.edge_v


Light = PointLight | SpotLight | DirectionalLight | RectLight


# ----------------------------------------------------------------------------------------- camera
class Keyframes:
    """Piecewise-linear interpolation of 3-vectors over time, extrapolated linearly past the ends.

    ``Keyframes([(t0, xyz0), (t1, xyz1), ...])``; called as ``k(t) -> (3,) float64``. Linear
    extrapolation keeps the motion at the first and last frame (to frames just outside the
    sequence) continuous.
    """

    def __init__(self, keys):
        keys = sorted((float(t), _vec3(p, "keyframe")) for t, p in keys)
        if not keys:
            raise SettingsError("Keyframes: expected at least one (time, xyz) key")
        self.times = np.array([k[0] for k in keys])
        if len(self.times) > 1 and np.any(np.diff(self.times) <= 0):
            raise SettingsError(f"Keyframes: times must be distinct, got {self.times.tolist()}")
        self.values = np.stack([k[1] for k in keys])

    def __call__(self, t: float) -> np.ndarray:
        ts, vs = self.times, self.values
        if len(ts) == 1:
            return vs[0].copy()
        i = int(np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2))
        w = (t - ts[i]) / (ts[i + 1] - ts[i])
        return vs[i] + w * (vs[i + 1] - vs[i])


def _as_track(x, name: str):
    """A callable ``t -> (3,)`` from a callable, a :class:`Keyframes`, a key list, or a constant."""
    if callable(x):
        return x
    a = np.asarray(x, dtype=object)
    if a.shape == (3,):
        c = _vec3(x, name)
        return lambda t: c.copy()
    return Keyframes(x)


@dataclass
class CameraPath:
    """A camera moving over time.

    Fields:
        eye: camera centre over time: a callable ``t -> (3,)``, a :class:`Keyframes`, a list of
            ``(time, xyz)`` keys, or a constant ``xyz``.
        target: the point looked at, same forms as ``eye``.
        up: world direction that appears upward in the image (constant).
        fov_y: vertical field of view in degrees: a number or a callable ``t -> degrees``.
    """

    eye: object
    target: object = (0.0, 0.0, 0.0)
    up: Sequence[float] = (0.0, 1.0, 0.0)
    fov_y: float | Callable[[float], float] = 45.0

    def __post_init__(self):
        self._eye = _as_track(self.eye, "CameraPath.eye")
        self._target = _as_track(self.target, "CameraPath.target")
        self.up = _unit(self.up, "CameraPath.up")
        self._static = not callable(self.eye) and not callable(self.target) and not callable(self.fov_y) \
            and np.asarray(self.eye, dtype=object).shape == (3,) \
            and np.asarray(self.target, dtype=object).shape == (3,)
        if not callable(self.fov_y):
            self.fov_y = float(self.fov_y)
            if not 0.0 < self.fov_y < 180.0:
                raise SettingsError(f"CameraPath.fov_y: expected in (0, 180) degrees, got {self.fov_y}")

    @property
    def is_static(self) -> bool:
        """True when eye, target and fov are constants (keyframes and callables count as moving)."""
        return self._static

    def eye_at(self, t: float) -> np.ndarray:
        return _vec3(self._eye(float(t)), "CameraPath.eye(t)")

    def target_at(self, t: float) -> np.ndarray:
        return _vec3(self._target(float(t)), "CameraPath.target(t)")

    def fov_at(self, t: float) -> float:
        return float(self.fov_y(float(t))) if callable(self.fov_y) else self.fov_y

    def view_from_world(self, t: float) -> torch.Tensor:
        """``(4, 4)`` float64 pose at time ``t``."""
        return look_at(self.eye_at(t), self.target_at(t), self.up)

    def camera(self, t: float, width: int, height: int, jitter=(0.0, 0.0)) -> Camera:
        """The pinhole camera (batch 1) at time ``t``; ``jitter`` in pixels (see tctorch.core.camera)."""
        return Camera.from_fov(self.fov_at(t), width, height, self.view_from_world(t), jitter=jitter)


# ------------------------------------------------------------------------------------------ scene
@dataclass
class Scene:
    """Objects, lights and a camera path on a frame clock.

    Fields:
        objects: the :class:`SceneObject` list (at least one).
        camera_path: the :class:`CameraPath`.
        lights: point, spot, directional and rectangular lights.
        fps: frames per second; frame ``k`` is at time ``k / fps`` seconds.
        name: a label.
        light_motion: None (the lights stand still), else ``t -> list of lights`` at time ``t``
            (:meth:`lights_at`); ``lights`` then holds the lights at ``t = 0``.
    """

    objects: list[SceneObject]
    camera_path: CameraPath
    lights: list = field(default_factory=list)
    fps: float = DEFAULT_FPS
    name: str = "scene"
    light_motion: Callable[[float], list] | None = None

    def __post_init__(self):
        self.objects = list(self.objects)
        if not self.objects:
            raise SettingsError(f"Scene {self.name!r}: expected at least one object, got none")
        for o in self.objects:
            if not isinstance(o, SceneObject):
                raise SettingsError(f"Scene {self.name!r}: objects must be SceneObject, got {type(o).__name__}")
        if not isinstance(self.camera_path, CameraPath):
            raise SettingsError(f"Scene {self.name!r}: camera_path must be a CameraPath")
        self.lights = list(self.lights)
        for li in self.lights:
            if not isinstance(li, (PointLight, SpotLight, DirectionalLight, RectLight)):
                raise SettingsError(f"Scene {self.name!r}: unknown light type {type(li).__name__}")
        if not (math.isfinite(float(self.fps)) and float(self.fps) > 0):
            raise SettingsError(f"Scene.fps: expected > 0, got {self.fps}")
        self.fps = float(self.fps)
        if self.light_motion is not None and not callable(self.light_motion):
            raise SettingsError(f"Scene {self.name!r}: light_motion must be None or a callable t -> lights")

    def lights_at(self, t: float) -> list:
        """The lights at time ``t``: ``lights`` itself unless the scene has a ``light_motion``."""
        if self.light_motion is None:
            return self.lights
        lights = list(self.light_motion(float(t)))
        for li in lights:
            if not isinstance(li, (PointLight, SpotLight, DirectionalLight, RectLight)):
                raise SettingsError(f"Scene {self.name!r}: light_motion({t}) gave a {type(li).__name__}")
        return lights

    def time(self, frame: float) -> float:
        """Seconds at ``frame`` (``frame / fps``); any real frame, negative included."""
        return float(frame) / self.fps

    def world_from_object(self, i: int, t: float) -> np.ndarray:
        """``(4, 4)`` float64 ``world_from_object`` of object ``i`` at time ``t``."""
        return self.objects[i].world_from_object(t)

    @property
    def moving_objects(self) -> list[int]:
        """Indices of the objects with a motion."""
        return [i for i, o in enumerate(self.objects) if not o.is_static]

    @property
    def static_objects(self) -> list[int]:
        return [i for i, o in enumerate(self.objects) if o.is_static]

    @property
    def is_static(self) -> bool:
        """No moving object and a static camera: every frame is the same image."""
        return not self.moving_objects and self.camera_path.is_static

    def camera(self, frame: int, width: int, height: int, jitter=(0.0, 0.0)) -> Camera:
        """The camera of ``frame`` (batch 1)."""
        return self.camera_path.camera(self.time(frame), width, height, jitter)

    def bounds(self, t: float = 0.0) -> np.ndarray:
        """``(2, 3)`` float64 world AABB of all objects at time ``t`` (moving ones via their rest box)."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i, o in enumerate(self.objects):
            b = np.asarray(o.mesh.bounds, dtype=np.float64)
            if not o.is_static:
                corners = np.array([[b[x, 0], b[y, 1], b[z, 2]] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
                m = self.world_from_object(i, t)
                b = corners @ m[:3, :3].T + m[:3, 3]
            lo, hi = np.minimum(lo, b.min(0)), np.maximum(hi, b.max(0))
        return np.stack([lo, hi])


__all__ = [
    "RIGID_TOLERANCE", "DEFAULT_FPS", "Motion", "check_rigid", "SceneObject", "PointLight", "SpotLight",
    "DirectionalLight", "RectLight", "Light", "Keyframes", "CameraPath", "Scene", "rigid_transform",
]


def rigid_transform(translation=(0.0, 0.0, 0.0), axis=(0.0, 1.0, 0.0), angle: float = 0.0,
                    scale: float = 1.0) -> np.ndarray:
    """``(4, 4)`` float64 ``[[s R, t], [0, 1]]``: rotate by ``angle`` radians about ``axis``, scale, translate.

    >>> rigid_transform((1, 2, 3))[:3, 3].tolist()
    [1.0, 2.0, 3.0]
    """
    a = _unit(axis, "axis")
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    r = np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
    m = np.eye(4)
    m[:3, :3] = float(scale) * r
    m[:3, 3] = _vec3(translation, "translation")
    return m
