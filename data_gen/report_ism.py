"""Demo-report section: one-bounce indirect light by imperfect shadow maps against the ray-traced truth.

``section(ctx)`` takes a :class:`data_gen.report.ReportContext` and returns the section's markdown
lines; it leaves an image panel (path traced, ISM, temporal ISM, |temporal - path traced|) in
``ctx.cache["report_ism.images"]`` (file name -> ``(H, W, 3)`` float in [0, 1]) for the report to
save. Every figure is measured in this run, on the demo's own frame: ``DEMO_VPLS`` VPLs shot from the
scene's lights (:class:`data_gen.vpl.VPLSampler`), ``DEMO_POINTS`` surface points, the ISM gather
(:func:`tctorch.techniques.ism.indirect`), the same VPLs with exact visibility
(:func:`data_gen.reference.vpl_indirect`, reference a) and path-traced one-bounce light
(:func:`data_gen.reference.path_traced_indirect`, reference b); ``TemporalISM`` over the frame held
still for ``STILL_FRAMES`` frames with a fresh VPL set each frame.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from tctorch.core.frame import FrameStream
from tctorch.techniques.ism import TemporalISM, build_ism, indirect
from tctorch.utils.metrics import rmse

from .reference import path_traced_indirect, vpl_indirect
from .report_registry import SectionOutput, register_section
from .vpl import SurfaceSampler, VPLSampler

__all__ = ["DEMO_VPLS", "DEMO_POINTS", "DEMO_SAMPLES", "STILL_FRAMES", "IMAGES_KEY", "section", "ism_section"]

DEMO_VPLS = 128  # VPLs per frame
DEMO_POINTS = 1 << 15  # scene points splatted into the maps
DEMO_SAMPLES = 64  # path-traced rays per pixel of reference (b)
STILL_FRAMES = 8  # frames of the temporal run (the view held still, new VPLs each frame)
SEPARATOR_PX = 2  # white gap between panels
DISPLAY_PERCENTILE = 99.0  # the path-traced image's percentile shown as white
IMAGES_KEY = "report_ism.images"  # where section() leaves its image panel in ctx.cache


def _display(x: torch.Tensor, white: float) -> np.ndarray:
    return (x[0].permute(1, 2, 0).detach().float() / white).clamp(0, 1).numpy()


def section(ctx) -> list[str]:
    """Markdown lines of the "Indirect light (ISM)" section (module notes)."""
    scene = ctx.scene
    if not scene.lights_at(ctx.time()):
        return [f"The scene {ctx.scene_name!r} has no light: no indirect light."]
    r = ctx.renderer
    gb, cam, t0 = ctx.gbuffer(), ctx.camera(), ctx.time()
    points = SurfaceSampler(scene, DEMO_POINTS, seed=0).points(t0)
    sampler = VPLSampler(r, DEMO_VPLS, seed=0, resample_fraction=1.0)
    vpls = sampler.vpls(t0)
    w0 = time.perf_counter()
    ism = indirect(gb, vpls, build_ism(vpls, points))
    ism_s = time.perf_counter() - w0
    w0 = time.perf_counter()
    exact = vpl_indirect(r, gb, vpls, t0)
    exact_s = time.perf_counter() - w0
    w0 = time.perf_counter()
    truth = path_traced_indirect(r, gb, t0, samples=DEMO_SAMPLES)
    truth_s = time.perf_counter() - w0
    still = replace(gb, motion=torch.zeros_like(gb.motion), prev_depth=gb.depth)
    stream, tism = FrameStream(), TemporalISM()
    spent = 0.0
    for _ in range(STILL_FRAMES):
        v = sampler.vpls(t0)
        w0 = time.perf_counter()
        est = indirect(gb, v, build_ism(v, points))
        smooth = tism.update(stream.next(still, cam, scene_static=True), est)
        spent += time.perf_counter() - w0
        sampler.advance()
    mask = gb.hit
    rows = [("ISM", ism, ism_s), ("exact visibility (a)", exact, exact_s),
            (f"temporal ISM, {STILL_FRAMES} still frames", smooth, spent / STILL_FRAMES),
            (f"path traced (b), {DEMO_SAMPLES} rays/px", truth, truth_s)]
    lines = [f"`tctorch.techniques.ism` on frame {ctx.start + ctx.frame}: {DEMO_VPLS} VPLs from the scene's lights, "
             f"{DEMO_POINTS} surface points, 32^2 paraboloid maps with pull-push. Indirect irradiance in W/m^2; "
             f"RMSE over the hit pixels against (a) the same VPLs with exact Embree visibility and (b) "
             f"path-traced one-bounce light. Temporal ISM: the view held still, a fresh VPL set every frame.", "",
             "| method | RMSE vs (a) | RMSE vs (b) | time (s/frame) |", "|---|---:|---:|---:|"]
    for name, img, sec in rows:
        lines.append(f"| {name} | {float(rmse(img, exact, mask)):.4f} | {float(rmse(img, truth, mask)):.4f} "
                     f"| {sec:.2f} |")
    lines += ["", "Image: path traced (b), ISM, temporal ISM, |temporal - path traced| (white = the path-traced "
              f"image's {DISPLAY_PERCENTILE:.0f}th percentile)."]
    vals = truth.permute(0, 2, 3, 1)[mask[:, 0]]
    white = float(torch.quantile(vals.float().reshape(-1), DISPLAY_PERCENTILE / 100)) if vals.numel() else 1.0
    white = white if white > 0 else 1.0
    gap = np.ones((gb.shape[1], SEPARATOR_PX, 3))
    panel = np.concatenate([_display(truth, white), gap, _display(ism, white), gap, _display(smooth, white), gap,
                            _display((smooth - truth).abs(), white)], 1)
    ctx.cache[IMAGES_KEY] = {"ism.png": panel}
    return lines


@register_section("Indirect light (ISM)", order=75)
def ism_section(ctx) -> SectionOutput:
    """The registered section: :func:`section`'s lines and its image panel."""
    lines = section(ctx)
    return SectionOutput("\n".join(lines), images=ctx.cache.pop(IMAGES_KEY, {}))
