"""Soft shadows against Embree's ray-traced truth (data_gen.reference.area_shadow) and Renderer.area_light_map.

The scene: a ground quad (y = 0), a square occluder quad at y = 1, a square light at y = 3 facing
down. Its penumbra on the ground has the analytic width ``size (z_r - z_b) / z_b`` (light-view
depths: receiver 3, occluder 2), with the visibility linear across it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from data_gen.raycast import Renderer
from data_gen.reference import area_shadow
from data_gen.scene import CameraPath, DirectionalLight, RectLight, Scene, SceneObject
from tctorch import GBuffer
from tctorch.core.errors import SettingsError
from tctorch.core.frame import FrameStream
from tctorch.techniques.soft_shadows import RectArea, TemporalSoftShadows, light_sample, pcss
from tctorch.utils.metrics import rmse

LIGHT_Y, OCC_Y = 3.0, 1.0
SIZE = 1.0  # the light's side
CONE = 60.0  # degrees of the point maps


def _quad(corner, edge_u, edge_v) -> trimesh.Trimesh:
    c, a, b = (np.asarray(x, dtype=np.float64) for x in (corner, edge_u, edge_v))
    return trimesh.Trimesh(np.stack([c, c + a, c + a + b, c + b]), np.array([[0, 1, 2], [0, 2, 3]]), process=False)


@pytest.fixture(scope="module")
def scene():
    ground = _quad((-4, 0, 4), (8, 0, 0), (0, 0, -8))  # normal +y
    occluder = _quad((-1, OCC_Y, 1), (2, 0, 0), (0, 0, -2))
    light = RectLight((-SIZE / 2, LIGHT_Y, -SIZE / 2), (SIZE, 0.0, 0.0), (0.0, 0.0, SIZE), 1.0)  # normal -y
    sc = Scene([SceneObject("ground", ground), SceneObject("occluder", occluder)],
               CameraPath(eye=(0.0, 6.0, 4.0), target=(0.0, 0.0, 0.0)), [light])
    return sc, Renderer(sc, threads=2), light


def _scanline(x0, x1, n):
    xs = torch.linspace(x0, x1, n, dtype=torch.float64)
    p = torch.stack((xs, torch.zeros_like(xs), torch.zeros_like(xs)), 0).view(1, 3, 1, n).float()
    nrm = torch.tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1).expand(1, 3, 1, n).contiguous()
    return xs, GBuffer(hit=torch.ones(1, 1, 1, n, dtype=torch.bool), position=p, normal=nrm, geometric_normal=nrm)


def _width(xs, vis):
    return float(xs[(vis >= 0.95).nonzero()[0]] - xs[(vis >= 0.05).nonzero()[0]])


def test_area_light_map_eye_and_bad_input(scene):
    sc, r, light = scene
    sm = r.area_light_map(light, (0.25, 0.75), 0.0, 64, CONE)
    assert sm.kind == "spot" and sm.size == (64, 64)
    assert torch.allclose(sm.camera.position[0], torch.as_tensor(light.points((0.25, 0.75))), atol=1e-9)
    assert r.area_light_map(light, (0.25, 0.75), 0.0, 64, CONE) is sm  # cached
    with pytest.raises(SettingsError):
        r.area_light_map(DirectionalLight((0, -1, 0)), (0.5, 0.5))
    with pytest.raises(SettingsError):
        r.area_light_map(light, (1.5, 0.5))


def test_pcss_penumbra_width_against_ray_traced_visibility(scene):
    # across the occluder's edge x = 1: the penumbra on the ground is centred at x = 1.5, of width
    # size (z_r - z_b) / z_b = 0.5 (0.45 from 0.05 to 0.95)
    sc, r, light = scene
    xs, gb = _scanline(1.0, 2.0, 201)
    truth = area_shadow(r, gb, light, 0.0, samples=256)[0, 0, 0].double()
    sm = r.area_light_map(light, (0.5, 0.5), 0.0, 512, CONE)
    res = pcss(gb, sm, RectArea.of(light), "PCSS-32")
    vis = res.visibility[0, 0, 0].double()
    z_r, z_b = LIGHT_Y, LIGHT_Y - OCC_Y  # light-view depths of the ground and the occluder
    analytic = 0.9 * SIZE * (z_r - z_b) / z_b  # the 0.05 -> 0.95 part of a linear ramp
    w_truth, w_pcss = _width(xs, truth), _width(xs, vis)
    assert abs(w_truth - analytic) <= 0.15 * analytic
    assert abs(w_pcss - w_truth) <= 0.15 * w_truth
    found = torch.isfinite(res.blocker_depth[0, 0, 0])
    pen = res.penumbra[0, 0, 0][found]
    assert torch.allclose(pen, torch.full_like(pen, analytic / 0.9), rtol=0.02)


@pytest.fixture
def one_thread():
    """256 small frames: torch's per-op threading costs more than it gains on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_temporal_converges_on_a_static_scene(scene, one_thread):
    sc, r, light = scene
    cam = sc.camera(0, 32, 24)
    gb = r.render(cam, 0.0, prev=(cam, 0.0))
    truth = area_shadow(r, gb, light, 0.0, samples=256)
    stream, tech = FrameStream(), TemporalSoftShadows()
    area = RectArea.of(light)
    for k in range(256):
        out = tech.update(stream.next(gb, cam, scene_static=True), r.area_light_map(light, light_sample(k), 0.0, 96,
                                                                                    CONE), area)
        if k == 0:
            first = float(rmse(out, truth, gb.hit))
    last = float(rmse(out, truth, gb.hit))
    assert last <= 0.02 and last < first
    assert not math.isnan(last)
