"""Demo-report section: amortized supersampling (tctorch.techniques.supersample) on the demo's camera path.

``section(ctx)`` runs over the report's frames (``ctx.camera(t)``, ``ctx.time(t)``, the scene's renderer):
per frame one G-buffer at each method's jitter, shaded by the fbm
:class:`~tctorch.utils.shading.ExpensiveShader` (one sample per pixel for every method), and:

* one sample per pixel at the pixel centre (no antialiasing);
* :class:`~tctorch.techniques.taa.TemporalAA` (neighbourhood-clipped TAA, its defaults and its Halton jitter);
* :class:`~tctorch.techniques.supersample.AmortizedSupersampler` (its defaults and its jitter schedule);

each against the same shader supersampled on a regular ``REFERENCE_GRID`` x ``REFERENCE_GRID`` grid of
sub-pixel positions, from the frame the supersampler has sampled all four quadrants (``WARMUP``) on.
Figures are measured in this run.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tctorch.core.frame import FrameStream
from tctorch.techniques.supersample import AmortizedSupersampler
from tctorch.techniques.taa import TemporalAA
from tctorch.utils.metrics import mse
from tctorch.utils.shading import ExpensiveShader

from .report_context import ReportContext
from .report_registry import SectionOutput, register_section
from .report_sections import _rgb, _side_by_side

OCTAVES = 6  # fbm octaves of the shader: fine texture to alias, at a cost the section can pay per sample
REFERENCE_GRID = 4  # the reference: the shader at 4 x 4 regular sub-pixel positions, averaged
WARMUP = 4  # frames before scoring: one cycle of the supersampler's four quadrants
METHODS = ("one sample per pixel", "clipped TAA", "amortized supersampling")


def _grid(n: int) -> list[tuple[float, float]]:
    return [((i + 0.5) / n - 0.5, (j + 0.5) / n - 0.5) for j in range(n) for i in range(n)]


@register_section("Amortized supersampling", order=78)
def section(ctx: ReportContext) -> SectionOutput:
    """Amortized supersampling over the demo's camera path: a table of RMSE and times, one image."""
    if ctx.frames <= WARMUP:
        return SectionOutput(f"Skipped: the demo has {ctx.frames} frames; scoring starts after {WARMUP} (one cycle "
                             f"of the supersampler's four quadrants).")
    shader = ExpensiveShader(octaves=OCTAVES)
    ss, taa = AmortizedSupersampler(), TemporalAA()
    streams = {"clipped TAA": FrameStream(), "amortized supersampling": FrameStream()}
    se = {m: [0.0, 0] for m in METHODS}  # squared error and count over every pixel of the scored frames
    times = {m: [] for m in METHODS[1:]}
    t_ref, motion, last = [], [], None
    for t in range(ctx.frames):
        cam = ctx.camera(t).with_jitter((0.0, 0.0))
        prev = (ctx.camera(max(t - 1, 0)).with_jitter((0.0, 0.0)), ctx.time(max(t - 1, 0)))
        outs = {}
        gb = ctx.renderer.render(cam, ctx.time(t), prev=prev)
        outs[METHODS[0]] = shader.image(gb, cam)
        if t and bool(gb.hit.any()):
            motion.append(float(gb.motion.norm(dim=1, keepdim=True)[gb.hit].median()))
        for m, tech in (("clipped TAA", taa), ("amortized supersampling", ss)):
            cj = cam.with_jitter(tech.next_jitter())
            gj = ctx.renderer.render(cj, ctx.time(t), prev=prev)
            sample = shader.image(gj, cj)
            frame = streams[m].next(gj, cj)
            s = time.perf_counter()
            outs[m] = tech.update(frame, sample)
            times[m].append(time.perf_counter() - s)
        if t < WARMUP:
            continue
        s = time.perf_counter()
        ref = sum(shader.image(ctx.renderer.render(c, ctx.time(t)), c)
                  for c in (cam.with_jitter(o) for o in _grid(REFERENCE_GRID))) / REFERENCE_GRID ** 2
        t_ref.append(time.perf_counter() - s)
        for m in METHODS:
            se[m][0] += float(mse(outs[m], ref)) * ref.numel()
            se[m][1] += ref.numel()
        last = (ref, outs)
    rmse = {m: math.sqrt(a / n) for m, (a, n) in se.items()}
    scored = ctx.frames - WARMUP
    lines = [f"`tctorch.techniques.supersample.AmortizedSupersampler` and `tctorch.techniques.taa.TemporalAA` "
             f"(defaults) over the {ctx.frames} demo frames, each method one sample per pixel per frame at its own "
             f"jitter, shaded by `ExpensiveShader(octaves={OCTAVES})`; RMSE (linear, every pixel, background 0) "
             f"against the same shader averaged over a {REFERENCE_GRID}x{REFERENCE_GRID} grid of sub-pixel "
             f"positions, pooled over frames {WARMUP}-{ctx.frames - 1} ({scored} frames; the first {WARMUP} fill the "
             "supersampler's four quadrant buffers).", "",
             "| method | RMSE | update (ms/frame) |", "|---|---:|---:|"]
    for m in METHODS:
        cost = f"{np.median(times[m]) * 1e3:.0f}" if m in times else "0"
        lines.append(f"| {m} | {rmse[m]:.4f} | {cost} |")
    lines += ["", f"- reference ({REFERENCE_GRID ** 2} renders and shadings per frame): "
              f"{np.median(t_ref) * 1e3:.0f} ms/frame (median)",
              f"- motion: median {np.median(motion) if motion else 0.0:.2f} px/frame at the surface pixels (each frame "
              "that moves resamples a history: the temporal methods' blur grows with it)",
              "", "Image (last frame): the reference, one sample per pixel, clipped TAA, amortized supersampling."]
    ref, outs = last
    panels = [_rgb(ref)] + [_rgb(outs[m]) for m in METHODS]
    ctx.cache["report_supersample"] = rmse
    return SectionOutput("\n".join(lines), images={"supersample.png": _side_by_side(*panels)})


__all__ = ["section"]
