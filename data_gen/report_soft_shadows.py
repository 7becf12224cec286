"""Demo-report section: soft shadows of the scene's area light (PCSS, temporal light sampling) against ray-traced truth.

``section(ctx)`` takes a :class:`data_gen.report.ReportContext` and returns the section's markdown
lines; it leaves an image panel (truth, PCSS-16, temporal, |temporal - truth|) in
``ctx.cache["report_soft_shadows.images"]`` (file name -> ``(H, W, 3)`` float in [0, 1]) for the
report to save. Every figure is measured in this run, on the demo's own frame.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from tctorch.core.frame import FrameStream
from tctorch.techniques.soft_shadows import RectArea, TemporalSoftShadows, light_sample, pcss
from tctorch.utils.metrics import rmse

from .reference import area_shadow, lights_of
from .report_registry import SectionOutput, register_section
from .scene import RectLight

__all__ = ["DEMO_MAP", "IMAGES_KEY", "section", "soft_shadows_section"]

DEMO_MAP = 512  # texels of every point map
STILL_FRAMES = 32  # frames of temporal light sampling on the reference frame held still
TRUTH_SAMPLES = 256  # 16 x 16 light strata per pixel (the ground truth)
MAP_CONE = 70.0  # degrees: the point maps see 140 degrees below the light
SEPARATOR_PX = 2  # white gap between panels
IMAGES_KEY = "report_soft_shadows.images"  # where section() leaves its image panel in ctx.cache


def _grey(x: torch.Tensor) -> np.ndarray:
    return x[0, 0].detach().float().clamp(0, 1).numpy()[..., None].repeat(3, -1)


def section(ctx) -> list[str]:
    """Markdown lines of the "Soft shadows" section (module notes)."""
    rects = lights_of(ctx.scene, RectLight)
    if not rects:
        return [f"The scene {ctx.scene_name!r} has no rectangular area light: no soft shadows."]
    rect, r = rects[0], ctx.renderer
    light = RectArea.of(rect)
    gb, cam, t0 = ctx.gbuffer(), ctx.camera(), ctx.time()
    truth = area_shadow(r, gb, rect, t0, samples=TRUTH_SAMPLES)
    hit = gb.hit
    pen = hit & (truth > 0) & (truth < 1)

    def errs(f):
        return float(rmse(f, truth, hit)), float(rmse(f, truth, pen)) if bool(pen.any()) else float("nan")

    w0 = time.perf_counter()
    centre = r.area_light_map(rect, (0.5, 0.5), t0, DEMO_MAP, MAP_CONE)
    map_s = time.perf_counter() - w0
    rows, outs = [], {}
    for name in ("PCSS-16", "PCSS-32"):
        w0 = time.perf_counter()
        outs[name] = pcss(gb, centre, light, name).visibility
        rows.append((name, *errs(outs[name]), time.perf_counter() - w0))
    # held still: the same view every frame, so no motion (the sequence's G-buffer carries the camera's)
    still = replace(gb, motion=torch.zeros_like(gb.motion), prev_depth=gb.depth) if gb.motion is not None else gb
    stream, tech = FrameStream(), TemporalSoftShadows()
    spent = 0.0
    for k in range(STILL_FRAMES):
        sm = r.area_light_map(rect, light_sample(k), t0, DEMO_MAP, MAP_CONE)
        frame = stream.next(still, cam, scene_static=True)
        w0 = time.perf_counter()
        outs["temporal"] = tech.update(frame, sm, light, centre)
        spent += time.perf_counter() - w0
    rows.append((f"temporal, {STILL_FRAMES} frames", *errs(outs["temporal"]), spent / STILL_FRAMES))
    lines = [f"`tctorch.techniques.soft_shadows` on frame {ctx.start + ctx.frame}, the scene's RectLight, against "
             f"`data_gen.reference.area_shadow` ({TRUTH_SAMPLES} stratified light samples per pixel). PCSS: one "
             f"{DEMO_MAP}^2 map from the light's centre (render {map_s:.2f} s). Temporal: the view held still, one "
             f"map per frame from `light_sample(k)`, its PCSS start from the centre map. Penumbra: truth strictly "
             f"between 0 and 1 ({int(pen.sum())} px).",
             "", "| method | RMSE hit px | RMSE penumbra | shading (ms/frame, map render apart) |",
             "|---|---:|---:|---:|"]
    for name, e_hit, e_pen, sec in rows:
        lines.append(f"| {name} | {e_hit:.4f} | {e_pen:.4f} | {sec * 1e3:.1f} |")
    lines += ["", "Image: truth, PCSS-16, temporal, |temporal - truth| (white = 1)."]
    gap = np.ones((gb.shape[1], SEPARATOR_PX, 3))
    panel = np.concatenate([_grey(truth), gap, _grey(outs["PCSS-16"]), gap, _grey(outs["temporal"]), gap,
                            _grey((outs["temporal"] - truth).abs())], 1)
    ctx.cache[IMAGES_KEY] = {"soft_shadows.png": panel}
    return lines


@register_section("Soft shadows", order=75)
def soft_shadows_section(ctx) -> SectionOutput:
    """The registered section: :func:`section`'s lines and its image panel."""
    lines = section(ctx)
    return SectionOutput("\n".join(lines), images=ctx.cache.pop(IMAGES_KEY, {}))
