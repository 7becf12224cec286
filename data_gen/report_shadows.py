"""Demo-report section: shadow maps and pixel-correct shadows against the ray-traced truth.

``section(ctx)`` takes a :class:`data_gen.report.ReportContext` and returns the section's markdown
lines; it leaves an image panel (truth, plain map, pixel-correct, error) in
``ctx.cache["report_shadows.images"]`` (file name -> ``(H, W, 3)`` float in [0, 1]) for the report
to save. Every figure is measured in this run, on the demo's own frames.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from tctorch.core.frame import FrameStream
from tctorch.techniques.shadows import PixelCorrectShadows, map_jitter, shadow_test
from tctorch.utils.metrics import edge_band, mean_abs_error, misclassified_fraction

from .reference import hard_shadow
from .report_registry import SectionOutput, register_section
from .scene import DirectionalLight, RectLight, SpotLight

__all__ = ["DEMO_MAP", "IMAGES_KEY", "section", "shadow_light", "shadows_section"]

DEMO_MAP = 512  # texels: the base shadow map (the comparison is plain at 4x that)
STILL_FRAMES = 16  # jittered frames accumulated on the reference frame held still
SPOT_FOR_AREA_CONE = 70.0  # degrees: the spot standing in for an area light (as benchmarks/shadows.py)
EDGE_WIDTH = 2  # px: the edge band (hit pixels within 2 px of a truth shadow edge)
SEPARATOR_PX = 2  # white gap between panels
IMAGES_KEY = "report_shadows.images"  # where section() leaves its image panel in ctx.cache


def shadow_light(scene):
    """The scene's first directional or spot light; an area light's stand-in spot; or None."""
    for li in scene.lights:
        if isinstance(li, (DirectionalLight, SpotLight)):
            return li
    for li in scene.lights:
        if isinstance(li, RectLight):
            return SpotLight(tuple(li.centre), tuple(li.normal),
                             cone_angle=SPOT_FOR_AREA_CONE)
    return None


def _grey(x: torch.Tensor) -> np.ndarray:
    return x[0, 0].detach().float().clamp(0, 1).numpy()[..., None].repeat(3, -1)


def section(ctx) -> list[str]:
    """Markdown lines of the "Shadows" section (module notes)."""
    light = shadow_light(ctx.scene)
    if light is None:
        return [f"The scene {ctx.scene_name!r} has no directional, spot or area light: no shadow maps."]
    r = ctx.renderer
    gb, cam, t0 = ctx.gbuffer(), ctx.camera(), ctx.time()
    truth = hard_shadow(r, gb, light, t0)
    band = edge_band(truth, gb.hit, EDGE_WIDTH)
    if not bool(band.any()):
        return [f"No shadow edge is visible in frame {ctx.start + ctx.frame}: nothing to compare."]

    def errs(f):
        return float(mean_abs_error(f, truth, band)), float(misclassified_fraction(f, truth, band))

    rows = []
    plain = {}
    for n in (DEMO_MAP, 4 * DEMO_MAP):
        w0 = time.perf_counter()
        sm = r.shadow_map(light, t0, n, fit_time=t0)
        render_s = time.perf_counter() - w0
        w0 = time.perf_counter()
        plain[n] = shadow_test(gb, sm).visibility
        rows.append((f"plain {n}^2", *errs(plain[n]), render_s, time.perf_counter() - w0))
    outs = {}
    # held still: the same view every frame, so no motion (the sequence's G-buffer carries the camera's)
    still = replace(gb, motion=torch.zeros_like(gb.motion), prev_depth=gb.depth)
    for update in ("ema", "nearest"):
        kw = dict(update=update)
        stream, pcs = FrameStream(), PixelCorrectShadows(**kw)
        spent = 0.0
        for k in range(STILL_FRAMES):
            sm = r.shadow_map(light, t0, DEMO_MAP, jitter=map_jitter(k), fit_time=t0)
            frame = stream.next(still, cam, scene_static=True)
            w0 = time.perf_counter()
            outs[update] = pcs.update(frame, sm)
            spent += time.perf_counter() - w0
        rows.append((f"pixel-correct ({update}) {DEMO_MAP}^2, {STILL_FRAMES} frames", *errs(outs[update]), None,
                     spent / STILL_FRAMES))
    lines = [f"`tctorch.techniques.shadows` on frame {ctx.start + ctx.frame}, {type(light).__name__} "
             f"(maps fitted to the scene's bounding sphere), against `data_gen.reference.hard_shadow` "
             f"(one exact ray per pixel). Edge band: hit pixels within {EDGE_WIDTH} px of a truth shadow edge "
             f"({int(band.sum())} px). Pixel-correct: the view held still for {STILL_FRAMES} frames, the map "
             f"jittered by `map_jitter(k)` each frame.", "",
             "| method | edge mean abs error | edge misclassified | map render (s) | test + history (ms/frame) |",
             "|---|---:|---:|---:|---:|"]
    for name, e, wrong, render_s, test_s in rows:
        rs = "same map" if render_s is None else f"{render_s:.2f}"
        lines.append(f"| {name} | {e:.4f} | {wrong:.4f} | {rs} | {test_s * 1e3:.1f} |")
    lines += ["", "Image: truth, plain, pixel-correct (nearest, the default), |pixel-correct - truth| (white = 1)."]
    gap = np.ones((gb.shape[1], SEPARATOR_PX, 3))
    panel = np.concatenate([_grey(truth), gap, _grey(plain[DEMO_MAP]), gap, _grey(outs["nearest"]), gap,
                            _grey((outs["nearest"] - truth).abs())], 1)
    ctx.cache[IMAGES_KEY] = {"shadows.png": panel}
    return lines


@register_section("Shadows", order=70)
def shadows_section(ctx) -> SectionOutput:
    """The registered section: :func:`section`'s lines and its image panel."""
    lines = section(ctx)
    return SectionOutput("\n".join(lines), images=ctx.cache.pop(IMAGES_KEY, {}))
