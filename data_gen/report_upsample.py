"""Demo-report section: spatio-temporal upsampling (tctorch.techniques.upsample) on the demo's frames.

``section(ctx)`` runs on the report's sequence (``ctx.gbuffer(t)``, ``ctx.camera(t)``, the scene's
renderer): per frame one low-resolution render at the cycling phase
(:func:`~tctorch.techniques.upsample.low_camera`), shaded by the fbm
:class:`~tctorch.utils.shading.ExpensiveShader`, upsampled by bilinear resize, the joint-bilateral
filter and :class:`~tctorch.techniques.upsample.SpatioTemporalUpsampler`, and compared with
shading every full-resolution pixel. Figures are measured in this run.
"""

from __future__ import annotations

import math
import time
from functools import partial

import numpy as np

from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.upsample import (
    SpatioTemporalUpsampler,
    joint_bilateral_upsample,
    low_camera,
    resize_upsample,
    sample_phase,
)
from tctorch.utils.metrics import mse
from tctorch.utils.shading import ExpensiveShader

from .report_context import ReportContext
from .report_registry import SectionOutput, register_section
from .report_sections import _rgb, _side_by_side

FACTORS = (4, 2)  # the first that divides the demo's image size is used
OCTAVES = 4  # fbm octaves of the shader (fewer than its default: the section shades every frame twice)
LOW_LAYERS = ("hit", "depth", "normal", "object_id", "albedo", "object_coordinates", "position")


def _psnr(se: float, n: int) -> float:
    return 10.0 * math.log10(n / se) if n and se > 0 else math.inf


def _fmt(x: float) -> str:
    return f"{x:.1f}" if math.isfinite(x) else ("exact" if x > 0 else "n/a")


@register_section("Spatio-temporal upsampling", order=80)
def section(ctx: ReportContext) -> SectionOutput:
    """Spatio-temporal upsampling over the demo sequence: a table of PSNR and times, one image."""
    factor = next((f for f in FACTORS if ctx.width % f == 0 and ctx.height % f == 0), None)
    if factor is None:
        return SectionOutput(f"Skipped: no factor of {FACTORS} divides the demo size {ctx.width}x{ctx.height}.")
    shader = ExpensiveShader(octaves=OCTAVES)
    stream = FrameStream()
    up = SpatioTemporalUpsampler(factor=factor)
    methods = ("bilinear", "joint bilateral", "spatio-temporal")
    se = {m: [0.0, 0, 0.0, 0] for m in methods}  # squared error and count over hits, then just-disoccluded
    times = {m: [] for m in methods}
    t_full, t_low = [], []
    last = None
    for t in range(ctx.frames):
        cam, gb = ctx.camera(t), ctx.gbuffer(t)
        s = time.perf_counter()
        ref = shader.image(gb, cam)
        t_full.append(time.perf_counter() - s)
        lcam = low_camera(cam, factor, sample_phase(t, factor))
        lgb = ctx.renderer.render(lcam, ctx.time(t), layers=LOW_LAYERS)
        s = time.perf_counter()
        low = shader.image(lgb, lcam)
        t_low.append(time.perf_counter() - s)
        frame = stream.next(gb, cam)
        taps = frame.taps(ReprojectSettings())
        dis = None if taps is None else gb.hit & ~taps.valid
        outs = {}
        for m, fn in (("bilinear", partial(resize_upsample, low, factor, lcam, cam)),
                      ("joint bilateral", partial(joint_bilateral_upsample, low, lgb, gb, factor, lcam, cam)),
                      ("spatio-temporal", partial(up.update, frame, low, lgb, lcam))):
            s = time.perf_counter()
            outs[m] = fn()
            times[m].append(time.perf_counter() - s)
            n = int(gb.hit.sum()) * 3
            se[m][0] += float(mse(outs[m], ref, gb.hit)) * n
            se[m][1] += n
            if dis is not None and bool(dis.any()):
                nd = int(dis.sum()) * 3
                se[m][2] += float(mse(outs[m], ref, dis)) * nd
                se[m][3] += nd
        last = (ref, outs)
    lines = [f"`tctorch.techniques.upsample` over the {ctx.frames} demo frames at {factor}x{factor}: each frame "
             f"one {ctx.width // factor}x{ctx.height // factor} render whose phase cycles through the "
             f"{factor * factor} sub-pixel positions, shaded by `ExpensiveShader(octaves={OCTAVES})` "
             f"({(ctx.width // factor) * (ctx.height // factor)} samples instead of {ctx.width * ctx.height}); "
             "PSNR (peak 1) against shading every full-resolution pixel, pooled over all frames, over hit pixels "
             "and over just-disoccluded pixels (a reprojection miss).", "",
             "| method | PSNR hit (dB) | PSNR disoccluded (dB) | upsample (ms/frame) |", "|---|---:|---:|---:|"]
    for m in methods:
        a = se[m]
        lines.append(f"| {m} | {_fmt(_psnr(a[0], a[1]))} | {_fmt(_psnr(a[2], a[3]))} | "
                     f"{np.median(times[m]) * 1e3:.0f} |")
    lines += ["", f"- shading: full resolution {np.median(t_full) * 1e3:.0f} ms/frame, low resolution "
              f"{np.median(t_low) * 1e3:.0f} ms/frame (median)",
              "", "Image (last frame): full-resolution shading, bilinear, joint bilateral, spatio-temporal."]
    ref, outs = last
    panels = [_rgb(ref)] + [_rgb(outs[m]) for m in methods]
    ctx.cache["report_upsample"] = {m: _psnr(se[m][0], se[m][1]) for m in methods}
    return SectionOutput("\n".join(lines), images={"upsample.png": _side_by_side(*panels)})


__all__ = ["section"]
