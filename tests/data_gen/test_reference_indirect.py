"""Ray-traced indirect light (data_gen.reference_indirect, re-exported by data_gen.reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from data_gen.raycast import Renderer
from data_gen.reference import path_traced_indirect, vpl_indirect
from data_gen.scene import CameraPath, PointLight, Scene, SceneObject
from data_gen.vpl import VPLSampler
from tctorch import GBuffer
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError
from tctorch.techniques.ism import indirect
from tctorch.utils.metrics import rmse


def _quad(corner, eu, ev):
    c, a, b = (np.asarray(x, float) for x in (corner, eu, ev))
    return trimesh.Trimesh(np.stack([c, c + a, c + a + b, c + b]), np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _corner_scene(wall=True, wall_albedo=(0.9, 0.3, 0.3), floor_albedo=(0.7, 0.7, 0.7)):
    """A floor (y = 0) and, optionally, a wall (x = -1) lit by a point light: the floor's indirect light
    comes from the wall."""
    objs = [SceneObject("floor", _quad((-1, 0, 1), (2, 0, 0), (0, 0, -2)), floor_albedo)]
    if wall:
        objs.append(SceneObject("wall", _quad((-1, 0, 1), (0, 0, -2), (0, 2, 0)), wall_albedo))
    return Scene(objs, CameraPath(eye=(0.3, 2.5, 2.0), target=(0.0, 0.0, 0.0), fov_y=50.0),
                 [PointLight((-0.3, 1.2, 0.0), 3.0)])


def _gb(scene, r, w=16, h=12):
    return r.render(scene.camera(0, w, h), 0.0)


def test_vpls_with_exact_visibility_converge_to_the_path_traced_reference():
    scene = _corner_scene()
    r = Renderer(scene, threads=2)
    gb = _gb(scene, r)
    truth = path_traced_indirect(r, gb, 0.0, samples=1024, seed=1)
    mask = gb.hit
    assert float(truth[:, 0][mask[:, 0]].mean()) > 0.01  # the red wall lights the floor
    errors = []
    for n in (16, 128, 1024):
        errs = [float(rmse(vpl_indirect(r, gb, VPLSampler(r, n, seed=s).vpls(0.0), 0.0, min_distance=0.02),
                           truth, mask)) for s in range(2)]
        errors.append(sum(errs) / len(errs))
    scale = float(truth[mask.expand_as(truth)].abs().mean())
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.25 * scale


def test_exact_visibility_with_nothing_in_between_is_the_unshadowed_gather():
    scene = _corner_scene()
    r = Renderer(scene, threads=1)
    gb = _gb(scene, r)
    v = VPLSampler(r, 32, seed=0).vpls(0.0)
    a = vpl_indirect(r, gb, v, 0.0)
    torch.testing.assert_close(a, indirect(gb, v, None), rtol=1e-4, atol=1e-6)  # two open planes
    again = vpl_indirect(r, gb, v, 0.0, max_rays=1000)
    torch.testing.assert_close(again, a, rtol=1e-5, atol=1e-7)


def test_path_traced_properties():
    open_floor = _corner_scene(wall=False)
    r = Renderer(open_floor, threads=1)
    gb = _gb(open_floor, r)
    assert float(path_traced_indirect(r, gb, 0.0, samples=16).abs().sum()) == 0  # nothing to bounce off
    black = _corner_scene(wall_albedo=(0.0, 0.0, 0.0), floor_albedo=(0.0, 0.0, 0.0))
    rb = Renderer(black, threads=1)
    assert float(path_traced_indirect(rb, _gb(black, rb), 0.0, samples=16).abs().sum()) == 0
    scene = _corner_scene()
    r2 = Renderer(scene, threads=1)
    gb2 = _gb(scene, r2)
    x = path_traced_indirect(r2, gb2, 0.0, samples=8, seed=3)
    assert torch.equal(x, path_traced_indirect(r2, gb2, 0.0, samples=8, seed=3, max_rays=37))
    assert x.shape == (1, 3, 12, 16) and x.dtype == torch.float32
    assert float(x[~gb2.hit.expand_as(x)].abs().sum()) == 0 and bool((x >= 0).all())
    # the floor's indirect light is red-tinted: the wall is red
    floor = gb2.object_id == 0
    assert float(x[:, 0:1][floor].sum()) > 2 * float(x[:, 1:2][floor].sum())


def test_bad_input():
    scene = _corner_scene()
    r = Renderer(scene, threads=1)
    gb = _gb(scene, r, 8, 6)
    v = VPLSampler(r, 4).vpls(0.0)
    pos = gb.position.clone()
    pos[0, 0, 3, 3] = math.nan
    hit = gb.hit.clone()
    hit[0, 0, 3, 3] = True
    bad = GBuffer(hit=hit, position=pos, normal=gb.normal)
    with pytest.raises(NonFiniteError):
        vpl_indirect(r, bad, v, 0.0)
    with pytest.raises(NonFiniteError):
        path_traced_indirect(r, bad, 0.0, samples=4)
    empty = GBuffer(hit=torch.zeros(1, 1, 0, 4, dtype=torch.bool), position=torch.zeros(1, 3, 0, 4),
                    normal=torch.zeros(1, 3, 0, 4))
    with pytest.raises(ShapeError):
        path_traced_indirect(r, empty, 0.0)
    with pytest.raises(ShapeError):
        vpl_indirect(r, GBuffer(hit=gb.hit), v, 0.0)
    with pytest.raises(SettingsError):
        vpl_indirect(r, gb, "vpls", 0.0)
    with pytest.raises(SettingsError):
        path_traced_indirect(r, gb, 0.0, samples=0)
    none = VPLSampler(r, 0).vpls(0.0)
    assert float(vpl_indirect(r, gb, none, 0.0).abs().sum()) == 0
    with pytest.raises(ShapeError):
        path_traced_indirect(r, gb, [0.0, 1.0])
