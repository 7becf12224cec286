"""Scene model (data_gen.scene) and the built-in scenes (data_gen.scenes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from data_gen.scene import (
    CameraPath,
    DirectionalLight,
    Keyframes,
    PointLight,
    RectLight,
    Scene,
    SceneObject,
    SpotLight,
    check_rigid,
    rigid_transform,
)
from data_gen.scenes import SCENE_NAMES, get_scene, sculpture_mesh
from tctorch import Camera

SMALL_SCULPTURE = 5  # icosphere level for tests: 20 * 4^5 = 20,480 triangles


def _box_object(name="box", motion=None):
    return SceneObject(name, trimesh.creation.box((1, 1, 1)), (0.5, 0.5, 0.5), motion)


def _path():
    return CameraPath(eye=(0.0, 0.0, 5.0))


# ------------------------------------------------------------------------------ SceneObject
def test_object_nan_vertex_names_the_object():
    m = trimesh.creation.box((1, 1, 1))
    v = np.array(m.vertices)
    v[3, 1] = np.nan
    with pytest.raises(ValueError, match="teapot.*NaN"):
        SceneObject("teapot", trimesh.Trimesh(v, m.faces, process=False))


def test_object_rejects_empty_and_bad_faces_and_albedo():
    with pytest.raises(ValueError, match="empty"):
        SceneObject("e", trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int), process=False))
    with pytest.raises(ValueError, match="faces"):
        SceneObject("f", trimesh.Trimesh(np.eye(3), np.array([[0, 1, 7]]), process=False))
    with pytest.raises(ValueError, match="albedo"):
        SceneObject("a", trimesh.creation.box(), (1.5, 0, 0))
    with pytest.raises(ValueError, match="trimesh"):
        SceneObject("m", "not a mesh")
    with pytest.raises(ValueError, match="callable"):
        SceneObject("c", trimesh.creation.box(), motion=np.eye(4))


def test_world_from_object_static_identity_and_rigid_check():
    assert np.array_equal(_box_object().world_from_object(3.0), np.eye(4))
    moving = _box_object(motion=lambda t: rigid_transform((t, 0, 0), angle=t, scale=2.0))
    m = moving.world_from_object(0.5)
    assert m.shape == (4, 4) and m.dtype == np.float64 and m[0, 3] == 0.5
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(ValueError, match="rotation"):
        _box_object(motion=lambda t: shear).world_from_object(0.0)
    with pytest.raises(ValueError, match="finite"):
        check_rigid(np.full((4, 4), np.nan))
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        check_rigid(mirror)


def test_rigid_transform_rotates_about_axis():
    m = rigid_transform((1, 2, 3), axis=(0, 0, 1), angle=math.pi / 2)
    np.testing.assert_allclose(m[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])


# ----------------------------------------------------------------------------------- lights
def test_lights_validate_and_derive():
    r = RectLight((0, 2, 0), (1, 0, 0), (0, 0, 1), 3.0)
    np.testing.assert_allclose(r.normal, [0, -1, 0])
    assert r.area == pytest.approx(1.0)
    np.testing.assert_allclose(r.centre, [0.5, 2, 0.5])
    np.testing.assert_allclose(r.points([[0, 0], [1, 1]]), [[0, 2, 0], [1, 2, 1]])
    np.testing.assert_allclose(r.intensity, [3, 3, 3])
    np.testing.assert_allclose(SpotLight((0, 0, 0), (0, 0, 5), 20).direction, [0, 0, 1])
    np.testing.assert_allclose(DirectionalLight((0, -2, 0), (1, 2, 3)).direction, [0, -1, 0])
    for bad in (lambda: RectLight((0, 0, 0), (1, 0, 0), (2, 0, 0)),
                lambda: SpotLight((0, 0, 0), (0, 0, 1), 95.0),
                lambda: DirectionalLight((0, 0, 0)),
                lambda: PointLight((0, 0, np.inf)),
                lambda: PointLight((0, 0, 0), -1.0)):
        with pytest.raises(ValueError):
            bad()


# ----------------------------------------------------------------------------------- camera
def test_keyframes_interpolate_and_extrapolate():
    k = Keyframes([(0.0, (0, 0, 0)), (1.0, (2, 0, 0)), (2.0, (2, 4, 0))])
    np.testing.assert_allclose(k(0.5), [1, 0, 0])
    np.testing.assert_allclose(k(1.5), [2, 2, 0])
    np.testing.assert_allclose(k(-0.5), [-1, 0, 0])  # linear extrapolation keeps frame -1 moving
    np.testing.assert_allclose(k(3.0), [2, 8, 0])
    with pytest.raises(ValueError):
        Keyframes([(0.0, (0, 0, 0)), (0.0, (1, 0, 0))])


def test_camera_path_camera_and_static_flag():
    path = CameraPath(eye=[(0.0, (0, 0, 5)), (1.0, (1, 0, 5))], target=(0, 0, 0), fov_y=60.0)
    cam = path.camera(0.5, 40, 30, jitter=(0.25, -0.25))
    assert isinstance(cam, Camera) and (cam.width, cam.height) == (40, 30)
    np.testing.assert_allclose(cam.position[0].numpy(), [0.5, 0, 5], atol=1e-12)
    assert cam.jitter[0].tolist() == [0.25, -0.25]
    assert not path.is_static
    assert CameraPath(eye=(0, 0, 5)).is_static
    assert not CameraPath(eye=lambda t: np.array([t, 0.0, 5.0])).is_static
    with pytest.raises(ValueError):
        CameraPath(eye=(0, 0, 5), fov_y=0.0)
    with pytest.raises(ValueError):
        path.camera(0.0, 0, 30)  # tctorch.Camera rejects a zero size


# ------------------------------------------------------------------------------------ scene
def test_scene_empty_and_bad_members():
    with pytest.raises(ValueError, match="at least one object"):
        Scene([], _path())
    with pytest.raises(ValueError):
        Scene([_box_object()], "no path")
    with pytest.raises(ValueError):
        Scene([_box_object()], _path(), fps=0)
    with pytest.raises(ValueError, match="light"):
        Scene([_box_object()], _path(), lights=["lamp"])


def test_scene_clock_and_motion_queries():
    moving = _box_object("m", lambda t: rigid_transform((t, 0, 0)))
    s = Scene([_box_object("s"), moving], _path(), fps=25)
    assert s.time(50) == 2.0 and s.time(-1) == -0.04
    assert s.moving_objects == [1] and s.static_objects == [0]
    assert not s.is_static
    assert s.world_from_object(1, 2.0)[0, 3] == 2.0
    b = s.bounds(2.0)
    np.testing.assert_allclose(b, [[-0.5, -0.5, -0.5], [2.5, 0.5, 0.5]])
    assert Scene([_box_object()], _path()).is_static
    assert not Scene([_box_object()], CameraPath(eye=lambda t: np.array([t, 0.0, 5.0]))).is_static


# ------------------------------------------------------------------------------ built-ins
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_builtin_scenes_build_and_animate(name):
    kw = {"subdivisions": SMALL_SCULPTURE} if name == "sculpture" else {}
    s = get_scene(name, **kw)
    assert isinstance(s, Scene) and s.name == name
    assert s.lights
    if name == "static":
        assert s.is_static
        return
    assert s.moving_objects, "animated scenes need a moving object"
    assert not s.camera_path.is_static
    e0, e1 = s.camera_path.eye_at(s.time(0)), s.camera_path.eye_at(s.time(1))
    assert np.linalg.norm(e1 - e0) > 0
    i = s.moving_objects[0]
    assert not np.allclose(s.world_from_object(i, s.time(-1)), s.world_from_object(i, s.time(1)))


def test_get_scene_errors_list_names_and_options():
    with pytest.raises(ValueError, match="orbit"):
        get_scene("nope")
    with pytest.raises(ValueError, match="subdivisions"):
        get_scene("sculpture", detail=3)
    assert get_scene().name == "orbit"


def test_sculpture_full_size_is_large_cached_and_creased():
    big = sculpture_mesh()
    assert len(big.faces) >= 1_000_000
    assert sculpture_mesh() is big  # cached
    small = sculpture_mesh(SMALL_SCULPTURE)
    for m in (small, big):
        v = np.asarray(m.vertices)
        c = 0.5 * (m.bounds[0] + m.bounds[1])
        r = np.linalg.norm(v - c, axis=1)
        # deep creases / pits: a good share of the surface sits well inside the outer shell
        assert (r < 0.8 * r.max()).mean() > 0.15
    assert small.volume < 0.85 * small.convex_hull.volume
    with pytest.raises(ValueError):
        sculpture_mesh(0)
