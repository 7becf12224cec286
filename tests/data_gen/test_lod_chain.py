"""LOD chains (data_gen.lod): decimation, the disk cache, the level renderer, selection, a static transition."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from data_gen import lod, lod_run
from data_gen.lod import LodChain, LodRenderer, LodScene, decimate, lod_chain, plan, projected_radius
from data_gen.lod_run import run_transition
from data_gen.raycast import Renderer
from data_gen.scene import CameraPath, DirectionalLight, Scene, SceneObject, rigid_transform
from data_gen.scenes import sculpture_mesh
from tctorch.core.errors import SettingsError
from tctorch.core.frame import FrameStream
from tctorch.techniques.lod import COARSE, FINE, AlternateFrameDissolve, dissolve_combine, lod_keep

BOUNDS_TOLERANCE = 0.02  # fraction of the bounding-box diagonal a decimated level's bounds may move


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv(lod.LOD_CACHE_ENV, str(tmp_path / "lod"))


def _mesh():
    return sculpture_mesh(4)  # 5120 triangles, creased


def test_decimation_hits_the_counts_and_keeps_the_bounds():
    m = _mesh()
    chain = lod_chain(m, [1200, 300])
    assert chain.meshes[0] is m and chain.levels == 3
    diag = float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
    for want, level in zip((1200, 300), chain.meshes[1:]):
        assert abs(len(level.faces) - want) <= 0.05 * want
        assert np.abs(np.asarray(level.bounds) - np.asarray(m.bounds)).max() <= BOUNDS_TOLERANCE * diag


def test_chains_are_cached_on_disk(tmp_path):
    m = _mesh()
    a = lod_chain(m, [800, 200])
    files = list((tmp_path / "lod").glob("*.npz"))
    assert len(files) == 1
    b = lod_chain(m, [800, 200])  # read back
    for x, y in zip(a.meshes[1:], b.meshes[1:]):
        assert np.array_equal(x.vertices, y.vertices) and np.array_equal(x.faces, y.faces)
    lod_chain(m, [800, 100])  # other counts: another entry
    assert len(list((tmp_path / "lod").glob("*.npz"))) == 2
    lod_chain(m, [800], cache=False)
    assert len(list((tmp_path / "lod").glob("*.npz"))) == 2


def test_bad_chains():
    m = _mesh()
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    with pytest.raises(SettingsError, match="zero triangles"):
        LodChain((m, empty))
    with pytest.raises(SettingsError):
        LodChain(())
    with pytest.raises(SettingsError):
        lod_chain(empty, [10])
    with pytest.raises(SettingsError):
        lod_chain(m, [500, 800])  # not decreasing
    with pytest.raises(SettingsError):
        lod_chain(m, [6000])  # more than the mesh
    with pytest.raises(SettingsError):
        decimate(m, 0)  # a level with zero triangles
    scene = _scene()
    with pytest.raises(SettingsError, match="at least 2 levels"):
        LodScene(scene, {1: LodChain((scene.objects[1].mesh,))})  # an object with one level
    with pytest.raises(SettingsError, match="own mesh"):
        LodScene(scene, {1: lod_chain(m.copy(), [100])})


def _scene(eye=(0.0, 1.0, 4.0), moving=False):
    ground = trimesh.creation.box((6.0, 0.2, 6.0))
    ground.apply_translation((0.0, -0.1, 0.0))
    blob = _mesh()
    motion = (lambda t: rigid_transform((0.0, 0.0, 0.0), axis=(0, 1, 0), angle=0.3 * t)) if moving else None
    objs = [SceneObject("ground", ground), SceneObject("blob", blob, (0.8, 0.5, 0.4), motion)]
    return Scene(objs, CameraPath(eye=eye, target=(0.0, 0.9, 0.0), fov_y=40.0), [DirectionalLight((-0.3, -1.0, -0.4))])


def _lod_scene(**kw):
    s = _scene(**kw)
    return LodScene(s, {1: lod_chain(s.objects[1].mesh, [1000, 200])}, switches={1: (60.0, 25.0)}, band=0.3)


def test_renderer_traces_the_chosen_level_with_the_objects_id():
    ls = _lod_scene()
    r = LodRenderer(ls, threads=1)
    builds = r.renderer.scene_builds
    cam = ls.scene.camera(0, 64, 48)
    plain = Renderer(ls.scene, threads=1).render(cam, 0.0)
    for k, n in enumerate(ls.chains[1].triangles):
        gb = r.render(cam, 0.0, {1: k})
        assert set(gb.object_id.unique().tolist()) <= {-1, 0, 1}
        prim = gb.primitive_id[gb.object_id == 1]
        assert prim.numel() > 0 and int(prim.max()) < n
        if k == 0:  # level 0 is the scene's own mesh: the same pixels hit as the plain renderer's
            assert torch.equal(gb.hit, plain.hit)
            assert torch.equal(gb.object_id, plain.object_id)
            assert torch.allclose(gb.depth[gb.hit], plain.depth[plain.hit], rtol=1e-5)
    assert r.renderer.scene_builds == builds  # one BVH per level, built once
    assert r.rays_traced == 3 * 64 * 48
    with pytest.raises(SettingsError):
        r.render(cam, 0.0, {1: 3})
    with pytest.raises(SettingsError):
        r.render(cam, 0.0, {7: 0})


def test_renderer_hidden_parameter():
    s = _scene(moving=True)
    r = Renderer(s, threads=1)
    cam = s.camera(0, 48, 32)
    a = r.render(cam, 0.0, prev=(cam, -0.1))
    b = r.render(cam, 0.0, prev=(cam, -0.1), hidden=[])
    for name, x in a.items():
        assert torch.equal(x, getattr(b, name)), name
    c = r.render(cam, 0.0, hidden=[1])
    assert not bool((c.object_id == 1).any()) and bool((a.object_id == 1).any())
    with pytest.raises(SettingsError):
        r.render(cam, 0.0, hidden=[0])  # static objects share one Embree scene: they cannot be hidden
    with pytest.raises(SettingsError):
        r.render(cam, 0.0, hidden=3)


def test_selection_by_projected_size():
    near, far = _lod_scene(eye=(0.0, 1.0, 2.5)), _lod_scene(eye=(0.0, 1.0, 12.0))
    cams = [x.scene.camera(0, 160, 120) for x in (near, far)]
    sizes = [float(projected_radius(x, c, 0.0)[1]) for x, c in zip((near, far), cams)]
    assert sizes[0] > sizes[1] > 0
    assert sizes[0] / sizes[1] == pytest.approx((12.0 ** 2 + 0.01) ** 0.5 / (2.5 ** 2 + 0.01) ** 0.5, rel=0.05)
    levels = [int(plan(x, c, 0.0).level[1]) + (float(plan(x, c, 0.0).t[1]) >= 0.5) for x, c in zip((near, far), cams)]
    assert levels[0] < levels[1]
    behind = _lod_scene(eye=(0.0, 1.0, 0.1))
    assert math.isinf(float(projected_radius(behind, behind.scene.camera(0, 32, 24), 0.0)[1]))


def test_static_camera_transition_shows_each_level_exactly_at_its_ends():
    """Real renders: the fine level alone at t = 0, the coarse alone at t = 1, the both-LODs dissolve between."""
    ls = _lod_scene()
    r = LodRenderer(ls, threads=1)
    cam = ls.scene.camera(0, 64, 48)
    bufs = {}
    for side, level in ((FINE, 0), (COARSE, 1)):
        gb = r.render(cam, 0.0, {1: level}, prev=(cam, 0.0))
        bufs[side] = (gb, lod_run.shade(ls, gb))
    assert not torch.equal(bufs[FINE][1], bufs[COARSE][1])
    tech = AlternateFrameDissolve(texels_per_unit=8.0)
    stream = FrameStream()
    obj = (bufs[FINE][0].object_id == 1) | (bufs[COARSE][0].object_id == 1)  # either level's pixels
    for k, tv in enumerate(np.linspace(0.0, 1.0, 8)):  # frame 7 (t = 1) renders the coarse buffer
        side = tech.side_for(k)
        t = torch.tensor([0.0, tv], dtype=torch.float32)
        out = tech.update(stream.next(bufs[side][0], cam), bufs[side][1], t, side)
        (gf, sf), (gc, sc) = bufs[FINE], bufs[COARSE]
        both = dissolve_combine(sf, lod_keep(tech.texture(gf.object_coordinates), gf.object_id, t, FINE), gf.depth,
                                sc, lod_keep(tech.texture(gc.object_coordinates), gc.object_id, t, COARSE), gc.depth)
        if k == 0:
            assert torch.equal(out, sf)
        # between the ends: the both-LODs dissolve but where the reprojection misses (the levels more than
        # LOD_DEPTH_TOLERANCE apart, the other level's silhouette beyond this one's) and the rendered buffer shows
        differ = (out != both).any(1, keepdim=True)
        assert float(differ[obj].float().mean()) < 0.05
        assert not bool(differ[~obj].any())
    assert torch.equal(out, sc)


def test_run_transition_smoke():
    s = _scene()
    path = CameraPath(eye=lambda t: np.array([0.0, 1.0, 2.0 + 4.0 * t]), target=(0.0, 0.9, 0.0), fov_y=40.0)
    s = Scene(s.objects, path, s.lights)
    ls = LodScene(s, {1: lod_chain(s.objects[1].mesh, [1000, 200])}, switches={1: (30.0, 12.0)}, band=0.3)
    frames = list(run_transition(LodRenderer(ls, threads=1), range(0, 48, 6), 48, 32))
    assert any(f.plan.in_transition for f in frames)
    for f in frames:
        assert set(f.outputs) == set(lod_run.METHODS)
        for v in f.outputs.values():
            assert v.shape == (1, 3, 32, 48) and bool(torch.isfinite(v).all())
        assert f.rays["alternate-frame dissolve"] == 48 * 32
        if f.plan.in_transition:
            assert f.rays["both-LODs dissolve"] == 2 * 48 * 32


def test_measure_transitions_floor_excess_and_extra_methods():
    """The popping floor is the change of a render that does not switch: with one object in transition,
    every method's popping minus its popping above the floor is that frame's floor; an extra alternate
    technique is measured on the same frames as a method of its own."""
    from tctorch.core.reproject import ReprojectSettings
    from tctorch.techniques.lod import AlternateFrameDissolve

    s = _scene()
    path = CameraPath(eye=lambda t: np.array([0.0, 1.0, 2.0 + 4.0 * t]), target=(0.0, 0.9, 0.0), fov_y=40.0)
    s = Scene(s.objects, path, s.lights)
    ls = LodScene(s, {1: lod_chain(s.objects[1].mesh, [1000, 200])}, switches={1: (30.0, 12.0)}, band=0.3)
    near = AlternateFrameDissolve(reproject=ReprojectSettings(filter="nearest", normal=False, depth_tolerance=0.05))
    out = lod_run.measure_transitions(LodRenderer(ls, threads=1), range(0, 48, 2), 48, 32, extra={"nearest": near})
    assert set(out["methods"]) == set(lod_run.METHODS) | {"nearest"}
    floor = out["floor_per_frame"]
    assert floor and all(math.isfinite(x) and x >= 0 for x in floor)
    for m, v in out["methods"].items():
        assert len(v["popping_per_frame"]) == len(v["popping_excess_per_frame"]) == len(floor)
        for p, e, f in zip(v["popping_per_frame"], v["popping_excess_per_frame"], floor):
            assert abs((p - e) - f) < 1e-9, m
    assert out["methods"]["nearest"]["rays_per_frame"] == 48 * 32
    assert all(x is not None and 0 < x < 1 for x in out["steady_warp_rmse"].values())
