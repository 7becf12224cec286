"""VPLs and surface points from a scene (data_gen.vpl), with real Embree."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from data_gen.raycast import Renderer
from data_gen.scene import CameraPath, DirectionalLight, PointLight, RectLight, Scene, SceneObject, SpotLight
from data_gen.scenes import cornell_light
from data_gen.vpl import SurfaceSampler, VPLSampler, light_power
from tctorch.core.camera import transform_points
from tctorch.core.errors import SettingsError


def _closed_box(lights, albedo=(0.5, 0.25, 1.0)):
    box = trimesh.creation.box((4.0, 4.0, 4.0))
    box.invert()  # faces inward: the light is inside
    return Scene([SceneObject("room", box, albedo)], CameraPath(eye=(0, 0, 1.5), target=(0, 0, 0)), lights)


def test_every_ray_hits_a_closed_room_so_the_flux_is_power_times_albedo():
    for light in (PointLight((0.3, 0.2, -0.1), 2.0), SpotLight((0, 1, 0), (0, -1, 0.2), 40.0, 3.0),
                  RectLight((-0.5, 1.5, -0.5), (1, 0, 0), (0, 0, 1), 1.5)):
        scene = _closed_box([light])
        r = Renderer(scene, threads=1)
        v = VPLSampler(r, 200, seed=3).vpls(0.0)
        assert len(v) == 200 and bool((v.flux.sum(1) > 0).all())
        np.testing.assert_allclose(v.flux.sum(0).double().numpy(),
                                   light_power(light, r.scale) * np.array([0.5, 0.25, 1.0]), rtol=1e-5)
        assert bool((v.position.abs().amax(1) <= 2.0 + 1e-3).all())  # on the walls
        assert bool((v.position.abs().amax(1) >= 2.0 - 1e-2).all())
        inward = -v.position / v.position.norm(dim=1, keepdim=True)
        assert bool(((v.normal * inward).sum(1) > 0).all())  # the side the light came from


def test_power_weights_pick_the_lights():
    scene = _closed_box([PointLight((0, 0, 0), 1.0), PointLight((0.5, 0, 0), 3.0)], albedo=(1.0, 1.0, 1.0))
    r = Renderer(scene, threads=1)
    v = VPLSampler(r, 4000, seed=0).vpls(0.0)
    np.testing.assert_allclose(v.flux.sum(0).double().numpy(), [16 * math.pi] * 3, rtol=1e-5)


def test_directional_light_and_missed_rays():
    floor = trimesh.Trimesh(np.array([[-2, 0, -2], [2, 0, -2], [2, 0, 2], [-2, 0, 2]], float),
                            np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    scene = Scene([SceneObject("floor", floor, (0.5, 0.5, 0.5))], CameraPath(eye=(0, 3, 3)),
                  [DirectionalLight((0.0, -1.0, 0.0), 2.0)])
    r = Renderer(scene, threads=1)
    v = VPLSampler(r, 400, seed=1).vpls(0.0)
    live = v.flux.sum(1) > 0
    assert 0 < int(live.sum()) < 400  # the disk is wider than the floor: some rays miss (flux 0)
    assert bool(torch.isfinite(v.position).all())
    # every live VPL carries the same share: E pi R^2 / N x albedo; the live share is the floor's
    per = float(light_power(scene.lights[0], r.scale)[0]) / 400 * 0.5
    np.testing.assert_allclose(v.flux[live, 0].numpy(), per, rtol=1e-5)
    torch.testing.assert_close(v.normal[live], torch.tensor([0.0, 1.0, 0.0]).expand(int(live.sum()), 3))


def test_deterministic_kept_and_resampled():
    scene = cornell_light()
    r = Renderer(scene, threads=1)
    a, b = VPLSampler(r, 64, seed=5), VPLSampler(r, 64, seed=5)
    va, vb = a.vpls(0.0), b.vpls(0.0)
    assert torch.equal(va.position, vb.position) and torch.equal(va.flux, vb.flux)
    assert not torch.equal(VPLSampler(r, 64, seed=6).vpls(0.0).position, va.position)
    kept = VPLSampler(r, 64, seed=5, resample_fraction=0.0)
    kept.advance()
    assert torch.equal(kept.vpls(0.0).position, va.position) and torch.equal(kept.keys, va.key)
    re = VPLSampler(r, 64, seed=5, resample_fraction=0.25)
    idx = re.advance()
    assert idx.tolist() == list(range(16))
    vr = re.vpls(0.0)
    same = (vr.position == va.position).all(1)
    assert not bool(same[:16].all()) and bool(same[16:].all())
    assert bool((vr.key[:16] == va.key[:16] + 64).all()) and torch.equal(vr.key[16:], va.key[16:])
    assert re.advance().tolist() == list(range(16, 32))
    # the moving light moves the kept VPLs
    assert not torch.equal(a.vpls(1.0).position, va.position)
    with pytest.raises(SettingsError):
        VPLSampler(r, 8, resample_fraction=1.5)
    with pytest.raises(SettingsError):
        VPLSampler(scene, 8)
    empty = VPLSampler(r, 0).vpls(0.0)
    assert len(empty) == 0


def test_surface_points_are_area_weighted_and_move_with_their_object():
    scene = cornell_light()
    from data_gen.scenes import cornell
    moving = cornell()
    s = SurfaceSampler(moving, 4000, seed=2)
    assert len(s) == 4000
    p0 = s.points(0.0)
    total = sum(float(o.mesh.area) for o in moving.objects)
    assert float(p0.area.sum()) == pytest.approx(total, rel=1e-5)
    for i, o in enumerate(moving.objects):  # each object's share follows its area
        share = float((s.object_index == i).sum()) / 4000
        assert share == pytest.approx(float(o.mesh.area) / total, abs=2e-3)
    i = moving.moving_objects[0]
    rows = s.object_index == i
    m = torch.from_numpy(moving.world_from_object(i, 1.3))
    torch.testing.assert_close(s.points(1.3).position[rows].double(),
                               transform_points(m, s.local[rows]), atol=1e-5, rtol=0)
    assert torch.equal(s.points(1.3).position[~rows], p0.position[~rows])
    # on the surface: every point lies on its mesh (distance 0 to the closest triangle)
    o = moving.objects[i]
    _, dist, _ = trimesh.proximity.closest_point(o.mesh, s.local[rows].numpy())
    assert float(np.max(dist)) < 1e-9
    again = SurfaceSampler(moving, 4000, seed=2)
    assert torch.equal(again.local, s.local)
    assert len(SurfaceSampler(scene, 100).points(0.0)) == 100
