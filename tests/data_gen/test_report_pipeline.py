"""The frame-pipeline section of the demo report (data_gen.report_pipeline) on a tiny sequence."""

from __future__ import annotations

from types import SimpleNamespace

from data_gen import report_pipeline
from data_gen.raycast import Renderer
from data_gen.report_registry import SECTIONS
from data_gen.scenes import get_scene


def _ctx(name: str, frames: int = 3):
    scene = get_scene(name)
    r = Renderer(scene, threads=2)
    seq = []
    for f in range(frames):
        cam, prev = scene.camera(f, 32, 24), scene.camera(max(f - 1, 0), 32, 24)
        seq.append((r.render(cam, scene.time(f), prev=(prev, scene.time(max(f - 1, 0)))), cam))
    return SimpleNamespace(frames=frames, start=0, gbuffer=lambda t: seq[t][0], camera=lambda t: seq[t][1],
                           cache={})


def test_section_records_every_frame_and_the_skips():
    ctx = _ctx("static")
    lines = report_pipeline.section(ctx)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| frame")]
    assert len(rows) == 3
    recs = ctx.cache[report_pipeline.RECORDS_KEY]
    assert [r.index for r in recs] == [0, 1, 2]
    cells = [c.strip() for c in rows[1].strip("|").split("|")]
    assert cells[1] == "yes" and cells[3] == "yes"  # frame 1 of a static scene: static, scene_static told
    assert int(cells[4]) == recs[1].shaded and int(cells[8]) == recs[1].background > 0
    text = "\n".join(lines)
    assert "invalidation: frame 1, static frame" in text and "background" in text
    assert any(s.title == "Frame pipeline" for s in SECTIONS)


def test_section_on_a_moving_scene():
    ctx = _ctx("orbit")
    lines = report_pipeline.section(ctx)
    recs = ctx.cache[report_pipeline.RECORDS_KEY]
    # orbit's torus and pole move: the techniques find the moving objects on the frame
    assert recs[1].static is False and recs[1].objects_moving is True and recs[1].scene_static is None
    assert recs[1].shaded == recs[1].pixels - recs[1].background  # nothing has converged yet
    assert len([line for line in lines if line.startswith("| ")]) == 1 + 3  # the header and one row a frame
