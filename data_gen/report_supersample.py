"""Demo-report section: amortized supersampling (tctorch.techniques.supersample) on the demo's camera path.

``section(ctx)`` runs over the report's frames (``ctx.camera(t)``, ``ctx.time(t)``, the scene's renderer):
per frame one G-buffer at each method's jitter, shaded by the fbm
:class:`~tctorch.utils.shading.ExpensiveShader` (one sample per pixel for every method), and:

* one sample per pixel at the pixel centre (no antialiasing);
* :class:`~tctorch.techniques.taa.TemporalAA` (neighbourhood-clipped TAA, its defaults and its Halton jitter);
* :class:`~tctorch.techniques.supersample.AmortizedSupersampler` (its defaults and its jitter schedule);

each against the same shader supersampled on a regular ``REFERENCE_GRID`` x ``REFERENCE_GRID`` grid of
sub-pixel positions, from the frame the supersampler has sampled all four quadrants (``WARMUP``) on; and
the same methods over as many frames of the first frame's view held still, scored at the last (what a
history converges to where nothing moves; in motion the resampling of the history blurs it).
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


def _reference(ctx: ReportContext, shader: ExpensiveShader, cam, t: float):
    """``(1, 3, H, W)`` the shader averaged over the ``REFERENCE_GRID`` x ``REFERENCE_GRID`` sub-pixel grid."""
    return sum(shader.image(ctx.renderer.render(c, t), c)
               for c in (cam.with_jitter(o) for o in _grid(REFERENCE_GRID))) / REFERENCE_GRID ** 2


class _Methods:
    """The section's three methods over one sequence of frames (each temporal method its own stream)."""

    def __init__(self, ctx: ReportContext, shader: ExpensiveShader):
        self.ctx, self.shader = ctx, shader
        self.techs = {"clipped TAA": TemporalAA(), "amortized supersampling": AmortizedSupersampler()}
        self.streams = {m: FrameStream() for m in self.techs}

    def step(self, cam, t: float, prev, times: dict | None):
        """One frame at ``cam`` (unjittered) and scene time ``t`` (``prev``: the previous camera and time):
        ``({method: (1, 3, H, W) output}, the unjittered G-buffer)``; each update's seconds appended to
        ``times[method]`` when given."""
        gb = self.ctx.renderer.render(cam, t, prev=prev)
        outs = {METHODS[0]: self.shader.image(gb, cam)}
        for m, tech in self.techs.items():
            cj = cam.with_jitter(tech.next_jitter())
            gj = self.ctx.renderer.render(cj, t, prev=prev)
            sample = self.shader.image(gj, cj)
            frame = self.streams[m].next(gj, cj)
            s = time.perf_counter()
            outs[m] = tech.update(frame, sample)
            if times is not None:
                times[m].append(time.perf_counter() - s)
        return outs, gb


@register_section("Amortized supersampling", order=78)
def section(ctx: ReportContext) -> SectionOutput:
    """Amortized supersampling over the demo's camera path: a table of RMSE and times, one image."""
    if ctx.frames <= WARMUP:
        return SectionOutput(f"Skipped: the demo has {ctx.frames} frames; scoring starts after {WARMUP} (one cycle "
                             f"of the supersampler's four quadrants).")
    shader = ExpensiveShader(octaves=OCTAVES)
    se = {m: [0.0, 0] for m in METHODS}  # squared error and count over every pixel of the scored frames
    times = {m: [] for m in METHODS[1:]}
    t_ref, motion, last = [], [], None
    run = _Methods(ctx, shader)
    for t in range(ctx.frames):
        cam = ctx.camera(t).with_jitter((0.0, 0.0))
        prev = (ctx.camera(max(t - 1, 0)).with_jitter((0.0, 0.0)), ctx.time(max(t - 1, 0)))
        outs, gb = run.step(cam, ctx.time(t), prev, times)
        if t and bool(gb.hit.any()):
            motion.append(float(gb.motion.norm(dim=1, keepdim=True)[gb.hit].median()))
        if t < WARMUP:
            continue
        s = time.perf_counter()
        ref = _reference(ctx, shader, cam, ctx.time(t))
        t_ref.append(time.perf_counter() - s)
        for m in METHODS:
            se[m][0] += float(mse(outs[m], ref)) * ref.numel()
            se[m][1] += ref.numel()
        last = (ref, outs)
    rmse = {m: math.sqrt(a / n) for m, (a, n) in se.items()}
    # held still: the first frame's view, as many frames, scored at the last
    still, cam0, t0 = _Methods(ctx, shader), ctx.camera(0).with_jitter((0.0, 0.0)), ctx.time(0)
    for _ in range(ctx.frames):
        outs_still, _ = still.step(cam0, t0, (cam0, t0), None)
    ref0 = _reference(ctx, shader, cam0, t0)
    rmse_still = {m: math.sqrt(float(mse(outs_still[m], ref0))) for m in METHODS}
    scored = ctx.frames - WARMUP
    lines = [f"`tctorch.techniques.supersample.AmortizedSupersampler` and `tctorch.techniques.taa.TemporalAA` "
             f"(defaults) over the {ctx.frames} demo frames, each method one sample per pixel per frame at its own "
             f"jitter, shaded by `ExpensiveShader(octaves={OCTAVES})`; RMSE (linear, every pixel, background 0) "
             f"against the same shader averaged over a {REFERENCE_GRID}x{REFERENCE_GRID} grid of sub-pixel "
             f"positions, pooled over frames {WARMUP}-{ctx.frames - 1} ({scored} frames; the first {WARMUP} fill the "
             "supersampler's four quadrant buffers).", "",
             f"Held still: the same methods over {ctx.frames} frames of frame 0's view, RMSE at the last.", "",
             "| method | RMSE | RMSE held still | update (ms/frame) |", "|---|---:|---:|---:|"]
    for m in METHODS:
        cost = f"{np.median(times[m]) * 1e3:.0f}" if m in times else "0"
        lines.append(f"| {m} | {rmse[m]:.4f} | {rmse_still[m]:.4f} | {cost} |")
    lines += ["", f"- reference ({REFERENCE_GRID ** 2} renders and shadings per frame): "
              f"{np.median(t_ref) * 1e3:.0f} ms/frame (median)",
              f"- motion: median {np.median(motion) if motion else 0.0:.2f} px/frame at the surface pixels (each frame "
              "that moves resamples a history: the temporal methods' blur grows with it)",
              "", "Image (last frame): the reference, one sample per pixel, clipped TAA, amortized supersampling."]
    ref, outs = last
    panels = [_rgb(ref)] + [_rgb(outs[m]) for m in METHODS]
    ctx.cache["report_supersample"] = rmse
    ctx.cache["report_supersample_still"] = rmse_still
    return SectionOutput("\n".join(lines), images={"supersample.png": _side_by_side(*panels)})


__all__ = ["section"]
