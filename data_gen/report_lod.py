"""Demo-report section: discrete LOD blending (tctorch.techniques.lod) through LOD switches of ``lod_field``.

``section(ctx)`` renders a window of the ``lod_field`` scene with its LOD chains
(:func:`data_gen.scenes.lod_field_lod`: five blobs at 2 to 16 units, the camera dollying along the row)
at the demo's width (at most :data:`MAX_WIDTH`), runs the hard switch, alpha blending, the both-LODs
dissolve and the alternate-frame dissolve on the same renders (:func:`data_gen.lod_run.measure_transitions`)
and reports popping, error against the both-LODs dissolve and per-frame cost, with an image of one
transition frame by each method. Every figure is measured in this run.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .lod import LodRenderer
from .lod_run import METHODS, measure_transitions
from .report_registry import SectionOutput, register_section

__all__ = ["MAX_WIDTH", "FRAMES", "IMAGE", "section", "lod_section"]

MAX_WIDTH = 320  # px: the section's renders (the scene has 20 Embree scenes; the demo's size may be larger)
FRAMES = (22, 38)  # the window of lod_field's dolly: several blobs pass a switch (t in (0, 1))
IMAGE = "lod.png"
GAMMA = 2.2  # display encoding of linear images
SEPARATOR_PX = 2  # white gap between panels


def _rgb(x: torch.Tensor) -> np.ndarray:
    return (x[0].detach().float().clamp(0, 1) ** (1.0 / GAMMA)).permute(1, 2, 0).numpy()


def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    if not math.isfinite(x):
        return "exact" if x > 0 else "n/a"
    return f"{x:.{digits}f}"


def section(ctx, frames=FRAMES) -> SectionOutput:
    """The section's markdown and image (module notes); ``ctx`` gives the demo's width and height."""
    from .scenes import lod_field_lod

    w = min(int(ctx.width), MAX_WIDTH)
    h = max(2, round(w * int(ctx.height) / int(ctx.width)))
    ls = lod_field_lod()
    renderer = LodRenderer(ls, threads=2)
    middle = (frames[0] + frames[1]) // 2
    r = measure_transitions(renderer, range(frames[0], frames[1]), w, h, keep=middle)
    lines = [f"`tctorch.techniques.lod` on `lod_field` (five blobs of 82 k triangles with levels of "
             f"{', '.join(str(n) for n in ls.chains[1].triangles[1:])} triangles, chosen by projected size with "
             f"transition bands of +-{ls.band:.0%}), frames {frames[0]}-{frames[1] - 1} at {w}x{h}: "
             f"{r['transition_frames']} frames with a transition, {r['hard_switches']} hard switches. Popping: the "
             "largest motion-compensated change over an object in transition, maximum over the frames; above "
             "the floor: minus the same change of a render that does not switch (its median "
             f"{_fmt(r['floor_median'], 4)}: what resampling the content alone gives); PSNR against the "
             "both-LODs dissolve over the transition region; cost: renders + shading + combination, per frame, "
             "against single-LOD rendering (the hard switch).", "",
             "| method | popping (max) | popping (median) | above the floor (max) | PSNR vs both-LODs (dB) | "
             "cost / single LOD | rays per frame |", "|---|---:|---:|---:|---:|---:|---:|"]
    for m in METHODS:
        v = r["methods"][m]
        lines.append(f"| {m} | {_fmt(v['popping_max'], 4)} | {_fmt(v['popping_median'], 4)} | "
                     f"{_fmt(v['popping_excess_max'], 4)} | {_fmt(v['psnr_vs_both_db'], 1)} | "
                     f"{_fmt(v['cost_ratio_of_medians'], 2)} | "
                     f"{v['rays_per_frame'] if v['rays_per_frame'] is not None else 'n/a'} |")
    images = {}
    kept = r.get("kept")
    if kept is not None:
        gap = np.ones((h, SEPARATOR_PX, 3))
        panels = []
        for m in METHODS:
            panels += [_rgb(kept.outputs[m]), gap]
        images[IMAGE] = np.concatenate(panels[:-1], 1)
        t = ", ".join(f"{ls.scene.objects[i].name} {float(kept.plan.t[i]):.2f}" for i in ls.chains
                      if float(kept.plan.t[i]) > 0)
        lines += ["", f"Image: frame {kept.index} ({t or 'no transition'}): "
                  f"{', '.join(METHODS)} (left to right)."]
    ctx.cache["report_lod"] = {m: r["methods"][m] for m in METHODS}
    return SectionOutput("\n".join(lines), images)


@register_section("Discrete LOD blending", order=90)
def lod_section(ctx) -> SectionOutput:
    """The registered section: :func:`section`."""
    return section(ctx)
