"""The ISM section of the demo report (data_gen.report_ism) on a small scene."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import trimesh

from data_gen import report_ism
from data_gen.raycast import Renderer
from data_gen.scene import CameraPath, PointLight, Scene, SceneObject


def _ctx(lights):
    floor = trimesh.Trimesh(np.array([[-2, 0, -2], [2, 0, -2], [2, 0, 2], [-2, 0, 2]], float),
                            np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation((0.0, 0.5, 0.0))
    scene = Scene([SceneObject("floor", floor), SceneObject("box", box, (0.8, 0.2, 0.2))],
                  CameraPath(eye=(0, 3, 4), target=(0, 0, 0)), lights=lights)
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, 24, 16)
    gb = r.render(cam, 0.0)
    return SimpleNamespace(scene=scene, scene_name="box", renderer=r, gbuffer=lambda: gb, camera=lambda: cam,
                           time=lambda: 0.0, start=0, frame=0, cache={})


def test_section_table_and_image(monkeypatch):
    monkeypatch.setattr(report_ism, "DEMO_VPLS", 16)
    monkeypatch.setattr(report_ism, "DEMO_POINTS", 2048)
    monkeypatch.setattr(report_ism, "DEMO_SAMPLES", 8)
    monkeypatch.setattr(report_ism, "STILL_FRAMES", 2)
    ctx = _ctx([PointLight((1.0, 2.0, 1.0), 5.0)])
    out = report_ism.ism_section(ctx)
    rows = [line for line in out.markdown.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert len(rows) == 4
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(math.isfinite(float(c)) for c in cells[1:])
    assert float(rows[1].strip("|").split("|")[1]) == 0.0  # (a) against itself
    img = out.images["ism.png"]
    assert img.shape[0] == 16 and img.shape[1] > 4 * 24 and 0.0 <= img.min() and img.max() <= 1.0


def test_section_without_light():
    assert "no light" in report_ism.section(_ctx([]))[0]
