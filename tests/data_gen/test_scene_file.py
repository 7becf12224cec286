"""data_gen.scene_file: scene descriptions and mesh / scene files (written by trimesh's own exporters),
through `tcgen render --scene FILE` and `tcgen dataset --scenes FILE,...`; bad files name the file and key."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import trimesh
from safetensors import safe_open

from data_gen.cli import main
from data_gen.raycast import Renderer
from data_gen.scene import DirectionalLight, RectLight, SpotLight
from data_gen.scene_file import (
    DEFAULT_ALBEDO,
    SceneFileError,
    load_scene,
    referenced_files,
    scene_file_digest,
    scene_label,
)
from data_gen.scenes import get_scene

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EXAMPLE = os.path.join(REPO, "examples", "scene.toml")
TINY = ["--frames", "2", "--size", "16x12", "--quiet"]


def pbr(mesh: trimesh.Trimesh, rgba) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(baseColorFactor=rgba))
    return mesh


@pytest.fixture(scope="module")
def gltf_scene():
    """A trimesh.Scene: a red box moved to x = 2, a grey sphere scaled by 0.5 and lifted, a rotated ground."""
    s = trimesh.Scene()
    s.add_geometry(pbr(trimesh.creation.box((1, 1, 1)), [204, 51, 25, 255]), node_name="box", geom_name="box",
                   transform=trimesh.transformations.translation_matrix([2.0, 0.5, 0.0]))
    lift = trimesh.transformations.translation_matrix([0.0, 1.0, 0.0]) @ trimesh.transformations.scale_matrix(0.5)
    s.add_geometry(trimesh.creation.icosphere(2), node_name="ball", geom_name="ball", transform=lift)
    s.add_geometry(pbr(trimesh.creation.box((6, 0.1, 6)), [128, 128, 128, 255]), node_name="ground",
                   geom_name="ground", transform=trimesh.transformations.rotation_matrix(0.3, [0, 1, 0]))
    return s


# ----------------------------------------------------------------------------- mesh / scene files
@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_node_transforms_colours_default_camera_and_sun(gltf_scene, tmp_path, suffix):
    path = str(tmp_path / f"things{suffix}")
    gltf_scene.export(path)
    scene = load_scene(path)
    assert scene.name == "things"
    objs = {o.name: o for o in scene.objects}
    assert set(objs) == {"box", "ball", "ground"}
    np.testing.assert_allclose(objs["box"].mesh.bounds, [[1.5, 0.0, -0.5], [2.5, 1.0, 0.5]], atol=1e-6)
    np.testing.assert_allclose(objs["ball"].mesh.bounds, [[-0.5, 0.5, -0.5], [0.5, 1.5, 0.5]], atol=1e-3)
    np.testing.assert_allclose(objs["box"].albedo, np.array([204, 51, 25]) / 255, atol=1e-6)
    assert objs["ball"].albedo == DEFAULT_ALBEDO  # no colour in the file
    assert all(o.is_static for o in scene.objects)
    (sun,) = scene.lights
    assert isinstance(sun, DirectionalLight)
    # the default orbit keeps the scene in view: every frame of a short clip sees most objects
    renderer = Renderer(scene, threads=1)
    for k in (0, 40):
        gb = renderer.render(scene.camera(k, 32, 24), scene.time(k))
        assert set(gb.object_id.unique().tolist()) >= {0, 1, 2}
    if suffix == ".gltf":
        assert len(referenced_files(path)) > 1  # its .bin buffers are part of the digest


def test_gltf_camera_is_used(gltf_scene, tmp_path):
    s = gltf_scene.copy()
    s.camera = trimesh.scene.Camera(resolution=(64, 48), fov=(60.0, 46.8))
    pose = trimesh.transformations.translation_matrix([0.0, 1.0, 6.0])  # glTF camera: looks down -z
    s.camera_transform = pose
    path = str(tmp_path / "withcam.glb")
    s.export(path)
    scene = load_scene(path)
    np.testing.assert_allclose(scene.camera_path.eye_at(3.0), [0.0, 1.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(scene.camera_path.target_at(0.0), [0.0, 1.0, 5.0], atol=1e-6)
    assert math.isclose(scene.camera_path.fov_at(0.0), 46.8, rel_tol=1e-3)


def test_obj_and_ply_from_trimesh_exporters(tmp_path):
    box = trimesh.creation.box((1, 2, 1))
    box.export(tmp_path / "plain.obj")
    scene = load_scene(str(tmp_path / "plain.obj"))
    (obj,) = scene.objects
    assert obj.albedo == DEFAULT_ALBEDO and len(obj.mesh.faces) == 12
    np.testing.assert_allclose(obj.mesh.bounds, box.bounds)
    coloured = trimesh.creation.icosphere(1)
    coloured.visual.vertex_colors = np.tile([[255, 0, 51, 255]], (len(coloured.vertices), 1))
    coloured.export(tmp_path / "ball.ply")
    (ball,) = load_scene(str(tmp_path / "ball.ply")).objects
    np.testing.assert_allclose(ball.albedo, [1.0, 0.0, 0.2], atol=1e-6)


# ------------------------------------------------------------------------------------ descriptions
def test_example_description(tmp_path):
    scene = load_scene(EXAMPLE)
    names = [o.name for o in scene.objects]
    assert names == ["ground", "gem", "ball", "block", "ring"] and scene.name == "example"
    assert {type(li) for li in scene.lights} == {DirectionalLight, RectLight}
    gem = scene.objects[1]
    np.testing.assert_allclose(gem.albedo, [0.2, 0.5, 0.9], atol=3e-3)  # the OBJ material's Kd (8-bit)
    # keyframes in the placed frame: the gem spins in place at its position (-1.5, 0, 0.5), scale 1.2
    m = scene.world_from_object(1, 2.0)
    np.testing.assert_allclose(m[:3, 3], [-1.5, 0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(m[:3, :3] / 1.2, trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0])[:3, :3],
                               atol=1e-9)
    # the ball: linear between keys, looping with a 4 s period
    np.testing.assert_allclose(scene.world_from_object(2, 1.0)[:3, 3], [1.5, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(scene.world_from_object(2, 5.0), scene.world_from_object(2, 1.0), atol=1e-9)
    # the ring (no loop): slerp halfway is half the angle, scale interpolated, then held past the end
    ring = scene.world_from_object(4, 1.5)
    assert math.isclose(np.linalg.det(ring[:3, :3]) ** (1 / 3), 1.1, rel_tol=1e-9)
    np.testing.assert_allclose(ring[:3, :3] / 1.1, trimesh.transformations.rotation_matrix(math.radians(60), [1, 0, 0])
                               [:3, :3], atol=1e-9)
    assert math.isclose(np.linalg.det(scene.world_from_object(4, 9.0)[:3, :3]) ** (1 / 3), 1.2, rel_tol=1e-9)
    assert scene.objects[0].is_static and scene.objects[3].is_static
    np.testing.assert_allclose(scene.camera_path.eye_at(12.0), scene.camera_path.eye_at(0.0))
    assert get_scene(EXAMPLE).name == "example"  # the built-in lookup takes scene files too


def test_json_description_with_a_trimesh_mesh_and_every_light(tmp_path):
    trimesh.creation.cylinder(radius=0.3, height=1.0).export(tmp_path / "post.ply")
    desc = {
        "name": "json_scene", "fps": 30,
        "objects": [
            {"name": "floor", "shape": "plane", "size": [8, 8]},
            {"name": "post", "mesh": "post.ply", "albedo": [0.1, 0.2, 0.3],
             "keyframes": [{"time": 0, "position": [0, 0.5, 0]},
                           {"time": 2, "position": [2, 0.5, 0], "rotation": {"axis": [0, 1, 0], "degrees": 90}}]},
            {"shape": "capsule", "radius": 0.2, "height": 0.5, "position": [-1, 0.5, 0]},
            {"shape": "cylinder", "radius": 0.2, "height": 0.5, "position": [1, 0.25, 1]},
        ],
        "lights": [{"type": "point", "position": [0, 3, 0], "intensity": 5},
                   {"type": "spot", "position": [0, 3, 0], "direction": [0, -1, 0], "cone_angle": 40,
                    "intensity": [1, 2, 3]},
                   {"type": "rect", "corner": [-0.5, 2.5, -0.5], "edge_u": [0, 0, 1], "edge_v": [1, 0, 0],
                    "two_sided": True}],
        "camera": {"orbit": {"radius": 5, "height": 2, "speed": 0.5, "phase": 90}},
    }
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(desc))
    scene = load_scene(str(path))
    assert scene.fps == 30.0 and [o.name for o in scene.objects] == ["floor", "post", "object2", "object3"]
    np.testing.assert_allclose(scene.world_from_object(1, 1.0)[:3, 3], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(scene.world_from_object(1, -1.0)[:3, 3], [-1.0, 0.5, 0.0])  # extrapolated
    assert isinstance(scene.lights[1], SpotLight) and scene.lights[2].two_sided
    np.testing.assert_allclose(scene.camera_path.eye_at(0.0)[[0, 2]], [0.0, 5.0], atol=1e-9)
    gb = Renderer(scene, threads=1).render(scene.camera(0, 16, 12), 0.0)
    assert gb.hit.any()


# --------------------------------------------------------------------------------------- bad files
def _description(tmp_path, objects, **top) -> str:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**top, "objects": objects}))
    return str(path)


def test_bad_files_name_the_file_and_the_key(tmp_path):
    nan = trimesh.creation.box((1, 1, 1))
    nan = trimesh.Trimesh(nan.vertices.copy(), nan.faces, process=False)
    nan.vertices[3, 1] = np.nan
    nan.export(tmp_path / "nan.obj")
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], [[0, 1, 2], [1, 2, 3]], process=False)
    flat.export(tmp_path / "flat.ply")
    cases = [
        ([{"mesh": "missing.obj"}], {}, r"bad\.json: objects\[0\]\.mesh: mesh file 'missing\.obj' not found"),
        ([{"mesh": "nan.obj"}], {}, r"bad\.json: objects\[0\]\.mesh\(.*\): 1 vertices with NaN"),
        ([{"shape": "box", "albdo": [1, 0, 0]}], {}, r"bad\.json: objects\[0\]\.albdo: unknown key 'albdo'"),
        ([{"mesh": "flat.ply"}], {}, r"bad\.json: objects\[0\]\.mesh\(.*\): the mesh has zero area"),
        ([{"shape": "box"}], {"colour": 1}, r"bad\.json: colour: unknown key"),
        ([{"shape": "cone"}], {}, r"bad\.json: objects\[0\]\.shape: unknown shape 'cone'"),
        ([{"shape": "box", "radius": 1}], {}, r"objects\[0\]\.radius: not a parameter of shape 'box'"),
        ([{"shape": "box", "albedo": [2, 0, 0]}], {}, r"objects\[0\]\.albedo: expected linear RGB in \[0, 1\]"),
        ([{"shape": "box", "keyframes": [{"time": 0}, {"time": 0}]}], {}, r"objects\[0\]\.keyframes: .*distinct"),
        ([{"shape": "box", "keyframes": [{"position": [0, 0, 0]}]}], {},
         r"objects\[0\]\.keyframes\[0\]\.time: missing"),
        ([{"shape": "box", "scale": -1}], {}, r"objects\[0\]\.scale: expected a number > 0"),
        ([{"shape": "sphere", "radius": "big"}], {}, r"objects\[0\]\.radius: expected a finite number"),
        ([{"shape": "box", "mesh": "x.obj"}], {}, r"objects\[0\]: give exactly one of mesh"),
        ([], {"name": "empty"}, r"bad\.json: objects: expected a non-empty list"),
    ]
    for objects, top, pattern in cases:
        with pytest.raises(SceneFileError, match=pattern):
            load_scene(_description(tmp_path, objects, **top))
    light = tmp_path / "light.json"
    for lights, pattern in (([{"type": "laser"}], r"lights\[0\]\.type: unknown light type 'laser'"),
                            ([{"type": "point", "intensity": 1}], r"lights\[0\]\.position: missing"),
                            ([{"type": "point", "position": [0, 1, 0], "colour": 1}], r"lights\[0\]\.colour: unknown"),
                            ([{"type": "rect", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [2, 0, 0]}],
                             r"lights\[0\]: RectLight: edge_u and edge_v")):
        light.write_text(json.dumps({"objects": [{"shape": "box"}], "lights": lights}))
        with pytest.raises(SceneFileError, match=f"light.json: {pattern}"):
            load_scene(str(light))
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"objects": [{"shape": "box"}], "camera": {"eye": [0, 0, 0], "target": [0, 0, 0]}}))
    with pytest.raises(SceneFileError, match="cam.json: camera"):
        load_scene(str(cam))
    cam.write_text(json.dumps({"objects": [{"shape": "box"}], "camera": {"target": [0, 1, 0]}}))
    with pytest.raises(SceneFileError, match=r"cam.json: camera\.eye: missing"):
        load_scene(str(cam))
    cam.write_text(json.dumps({"objects": [{"shape": "box"}], "camera": {"orbit": {}, "up": [0, 0, 0]}}))
    with pytest.raises(SceneFileError, match=r"cam.json: camera\.up: .*non-zero"):
        load_scene(str(cam))
    cam.write_text(json.dumps({"objects": [{"shape": "box"}], "camera": {"orbit": {"radius": 2, "spin": 1}}}))
    with pytest.raises(SceneFileError, match=r"cam.json: camera\.orbit\.spin: unknown key"):
        load_scene(str(cam))
    (tmp_path / "broken.toml").write_text("objects = [\n")
    with pytest.raises(SceneFileError, match="broken.toml: not valid TOML"):
        load_scene(str(tmp_path / "broken.toml"))
    # plain mesh files: the same checks, naming the file
    with pytest.raises(SceneFileError, match=r"nan\.obj: node .*: 1 vertices with NaN"):
        load_scene(str(tmp_path / "nan.obj"))
    with pytest.raises(SceneFileError, match=r"flat\.ply: node .*zero area"):
        load_scene(str(tmp_path / "flat.ply"))
    with pytest.raises(SceneFileError, match="nothere.glb: scene file not found"):
        load_scene(str(tmp_path / "nothere.glb"))


# ------------------------------------------------------------------------------------ command line
def test_cli_render_scene_file(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["render", "--scene", EXAMPLE, "--out", str(out), *TINY]) == 0
    with safe_open(str(out / "scene_seed0.safetensors"), framework="pt") as f:
        hit, motion = f.get_tensor("hit"), f.get_tensor("motion")
    assert hit.shape == (2, 1, 12, 16) and hit.any()
    assert motion.abs().amax() > 0  # the camera moves
    assert main(["render", "--scene", str(tmp_path / "none.toml"), "--out", str(out), *TINY]) == 2
    assert "none.toml: scene file not found" in capsys.readouterr().err


def test_cli_dataset_records_the_scene_hash_and_regenerates_a_changed_file(tmp_path):
    work = tmp_path / "assets"
    work.mkdir()
    trimesh.creation.box((1, 1, 1)).export(work / "cube.obj")
    desc = work / "cubes.toml"
    desc.write_text('[[objects]]\nshape = "plane"\n[[objects]]\nmesh = "cube.obj"\nposition = [0, 0.5, 0]\n'
                    '[[lights]]\ntype = "rect"\ncorner = [-1, 3, -1]\nedge_u = [2, 0, 0]\nedge_v = [0, 0, 2]\n')
    out = tmp_path / "ds"
    args = ["dataset", "--scenes", f"{desc},cornell", "--sequences", "1", "--frames", "2", "--size", "16x12",
            "--reference-samples", "4", "--workers", "1", "--threads", "1", "--quiet", "--out", str(out)]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    entries = {e["file"]: e for e in manifest["sequences"]}
    assert set(entries) == {"cubes_0000.safetensors", "cornell_0000.safetensors"}
    digest = scene_file_digest(str(desc))
    assert entries["cubes_0000.safetensors"]["scene_sha256"] == digest
    assert "scene_sha256" not in entries["cornell_0000.safetensors"]
    with safe_open(str(out / "cubes_0000.safetensors"), framework="pt") as f:
        assert f.metadata()["scene_sha256"] == digest and f.metadata()["scene"] == scene_label(str(desc))
        assert f.get_tensor("reference").abs().amax() > 0
    first = entries["cubes_0000.safetensors"]["sha256"]
    # unchanged: nothing to do; a changed mesh (not the description): that sequence is made again
    assert main(args) == 0
    assert json.loads((out / "manifest.json").read_text()) == manifest
    trimesh.creation.box((1, 2, 1)).export(work / "cube.obj")
    assert scene_file_digest(str(desc)) != digest
    from data_gen.dataset import DatasetSettings, generate_dataset
    s = DatasetSettings(scenes=(str(desc), "cornell"), sequences=1, frames=2, width=16, height=12,
                        reference_samples=4)
    summary = generate_dataset(str(out), s, workers=1, threads=1, progress=False)
    assert summary["generated"] == 1 and summary["skipped"] == 1
    again = {e["file"]: e for e in json.loads((out / "manifest.json").read_text())["sequences"]}
    assert again["cubes_0000.safetensors"]["sha256"] != first
    assert again["cubes_0000.safetensors"]["scene_sha256"] == scene_file_digest(str(desc))
    # two scene files with one stem would share file names: refused before any work
    other = tmp_path / "cubes.toml"
    other.write_text(desc.read_text().replace('"cube.obj"', '"assets/cube.obj"'))
    assert main(["dataset", "--scenes", f"{desc},{other}", "--out", str(tmp_path / "clash"), "--quiet"]) == 2


def test_toml_unknown_key_names_the_file_and_the_key(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text('[[objects]]\nshape = "box"\n[[objects]]\nshape = "sphere"\nalbdo = [1, 0, 0]\n')
    with pytest.raises(SceneFileError, match=r"typo\.toml: objects\[1\]\.albdo: unknown key 'albdo'; known: name"):
        load_scene(str(path))
