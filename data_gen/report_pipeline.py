"""Demo-report section: the frame pipeline's record (:class:`tctorch.pipeline.FrameRecord`) per frame.

The demo's sequence goes through a :class:`~tctorch.pipeline.FramePipeline` (a reprojection cache of a
Lambert shading with every skip on, and TemporalSSAO); the section tabulates, per frame, what the
pipeline decided from the frame's inputs (static frame, moving objects, what the techniques were
told), the pixels shaded, the cache misses, the converged pixels left alone and the refreshed ones,
the pixels TSSAO kept without samples, the reprojection tap sets and the time of each step, and
lists every skip with its reason. Every figure is measured in this run, on the demo's own frames.
"""

from __future__ import annotations

from tctorch.core.cache import ReprojectionCache
from tctorch.pipeline import FramePipeline, FrameRecord
from tctorch.techniques.tssao import TemporalSSAO
from tctorch.utils.shading import lambert

from .report_registry import register_section
from .report_sections import SUN

__all__ = ["AO_SAMPLES", "RECORDS_KEY", "record_rows", "section", "pipeline_section"]

AO_SAMPLES = 4  # TSSAO's new samples per pixel and frame in the demo (cheap: the section is a record)
RECORDS_KEY = "report_pipeline.records"  # where section() leaves the FrameRecords in ctx.cache


def record_rows(records: list[FrameRecord], first: int = 0) -> list[str]:
    """Markdown table lines of ``records`` (one row each; ``first`` is the sequence's first frame number)."""
    def flag(x):
        return "-" if x is None else ("yes" if x else "no")

    lines = ["| frame | static | objects moving | scene_static | shaded | of them misses | converged, kept | "
             "refreshed | background | reused (TSSAO) | tap sets | decide (ms) | cache (ms) | ao (ms) |",
             "|---:|:---:|:---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in records:
        ms = {k: f"{v * 1e3:.1f}" for k, v in r.seconds.items()}
        lines.append(f"| {first + r.index} | {flag(r.static)} | {flag(r.objects_moving)} | {flag(r.scene_static)} | "
                     f"{r.shaded} | {r.misses} | {r.converged} | {r.refreshed} | {r.background} | "
                     f"{sum(r.reused.values())} | {r.tap_sets} | {ms.get('decide', '-')} | {ms.get('cache', '-')} | "
                     f"{ms.get('ao', '-')} |")
    return lines


def section(ctx) -> list[str]:
    """Markdown lines of the "Frame pipeline" section (module notes)."""
    pipe = FramePipeline({"ao": TemporalSSAO(samples=AO_SAMPLES, normal="shading")}, cache=ReprojectionCache())
    for t in range(ctx.frames):
        gb, cam = ctx.gbuffer(t), ctx.camera(t)
        pipe.begin(gb, cam)
        out = lambert(gb.normal, gb.albedo, light_dir=SUN, hit=gb.hit)  # cheap: shaded everywhere, read on the mask
        pipe.finish(out)
    recs = pipe.records
    lines = ["`tctorch.pipeline.FramePipeline` over the sequence: the reprojection cache of a Lambert shading "
             f"(every skip on) and `TemporalSSAO(samples={AO_SAMPLES})`, sharing one set of reprojection taps per "
             "frame. Per frame, what the pipeline decided from the frame's inputs and what it did "
             "(`FrameRecord`).", ""]
    lines += record_rows(recs, ctx.start)
    surface = sum(r.pixels - r.background for r in recs)
    shaded = sum(r.shaded for r in recs)
    reasons = {}
    for r in recs:
        for k, why in r.skipped.items():
            reasons.setdefault(k, (ctx.start + r.index, why))
    lines += ["", f"- shaded {shaded} of {surface} surface pixels over the sequence "
              f"({shaded / max(surface, 1):.1%}); background pixels are never shaded",
              "- skipped (first frame it happened, reason):"]
    lines += [f"  - {k}: frame {f}, {why}" for k, (f, why) in sorted(reasons.items(), key=lambda kv: kv[1][0])]
    ctx.cache[RECORDS_KEY] = recs
    return lines


@register_section("Frame pipeline", order=45)
def pipeline_section(ctx) -> str:
    return "\n".join(section(ctx))
