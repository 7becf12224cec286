"""The soft-shadows section of the demo report (data_gen.report_soft_shadows) on a small scene."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import trimesh

from data_gen import report_soft_shadows
from data_gen.raycast import Renderer
from data_gen.scene import CameraPath, DirectionalLight, RectLight, Scene, SceneObject


def _ctx(lights):
    floor = trimesh.Trimesh(np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], float),
                            np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    box = trimesh.creation.box(extents=(1.0, 0.5, 1.0))
    box.apply_translation((0.0, 1.0, 0.0))
    scene = Scene([SceneObject("floor", floor), SceneObject("box", box)], CameraPath(eye=(0, 6, 4), target=(0, 0, 0)),
                  lights=lights)
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, 32, 24)
    gb = r.render(cam, 0.0, prev=(cam, 0.0))
    return SimpleNamespace(scene=scene, scene_name="box", renderer=r, gbuffer=lambda: gb, camera=lambda: cam,
                           time=lambda: 0.0, start=0, frame=0, cache={})


def test_section_table_and_image(monkeypatch):
    monkeypatch.setattr(report_soft_shadows, "DEMO_MAP", 64)
    monkeypatch.setattr(report_soft_shadows, "STILL_FRAMES", 3)
    monkeypatch.setattr(report_soft_shadows, "TRUTH_SAMPLES", 16)
    ctx = _ctx([RectLight((-0.5, 3.0, -0.5), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))])
    lines = report_soft_shadows.section(ctx)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| method")]
    assert len(rows) == 3
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(math.isfinite(float(c)) for c in cells[1:])
    img = ctx.cache["report_soft_shadows.images"]["soft_shadows.png"]
    assert img.shape[0] == 24 and img.shape[1] > 4 * 32 and 0.0 <= img.min() and img.max() <= 1.0


def test_section_without_an_area_light():
    ctx = _ctx([DirectionalLight((0.3, -1.0, 0.2))])
    assert "no rectangular area light" in report_soft_shadows.section(ctx)[0]
