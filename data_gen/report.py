"""The demo report: a contact sheet PNG and ``report.md``, built from a list of sections.

``tcgen demo`` renders a sequence, then calls :func:`build_report`, which runs every registered
section in order and writes ``report.md``; a section returns markdown (and optionally images,
which are saved next to the report and linked). The built-in sections are "Sequence" (scene,
size, timings, hit fraction, motion statistics, file size), "Contact sheet" (G-buffer layers of
a few frames plus ray-traced AO and shadows) and "Ground truth" (reference timings and values).

Adding a section (later issues add their techniques this way):

1. In a data_gen module (tctorch never imports data_gen), write a function of the context::

       from data_gen.report import SectionOutput, register_section

       @register_section("Temporal SSAO", order=50)
       def ssao_section(ctx):
           gt = ctx.ground_truth()["ao"]            # (1, 1, H, W) ray-traced AO of ctx.frame
           est = my_ssao(ctx.gbuffer())             # the full G-buffer of ctx.frame
           err = float((est - gt)[ctx.gbuffer().hit].abs().mean())
           return SectionOutput(f"Mean abs error vs ray-traced AO: {err:.4f}",
                                images={"ssao.png": to_rgb(est)})  # (H, W, 3) uint8/float in [0, 1]

2. Have the module imported before :func:`build_report` runs, so that the decorator has
   registered the section: a data_gen module by an import at the top of this module (as
   :mod:`data_gen.report_sections`, the technique sections, is), any other module by appending
   its name to :data:`SECTION_MODULES`, which :func:`build_report` imports first.

The registry itself (:class:`SectionOutput`, :func:`register_section`, :data:`SECTIONS`) lives
in :mod:`data_gen.report_registry` and the context in :mod:`data_gen.report_context`, so a
section module imports neither this module nor the report it joins.

A section may also return a plain markdown string. ``order`` sorts the sections (built-ins use
10, 20, 30); a section that raises is reported in ``report.md`` with its error and makes
:func:`build_report` return the failure, so the demo exits non-zero. Expensive shared results
belong in ``ctx.cache`` (e.g. :meth:`ReportContext.ground_truth` is computed once).
"""

from __future__ import annotations

import importlib
import math
import os
import time
import traceback

import numpy as np
import torch

from . import (  # noqa: F401  (importing them registers the sections)
    report_ism,
    report_lod,
    report_pipeline,
    report_sections,
    report_shadows,
    report_soft_shadows,
    report_supersample,
    report_upsample,
)
from .report_context import ReportContext
from .report_images import albedo_rgb, depth_rgb, flow_rgb, flow_wheel, grey_rgb, ids_rgb, motion_scale, normal_rgb
from .report_registry import SECTIONS, ReportSection, SectionOutput, register_section

SECTION_MODULES: list[str] = []  # modules of more sections (a user's), imported by build_report before it runs
SHEET_FRAMES = 3  # frames shown in the contact sheet (first, middle, last)


# ------------------------------------------------------------------------------ contact sheet
def sheet_frames(frames: int) -> list[int]:
    """Indices of the frames a contact sheet shows: first, middle, last (distinct)."""
    return sorted({0, frames // 2, frames - 1})[:SHEET_FRAMES]


def contact_sheet(ctx: ReportContext, path: str) -> None:
    """Write the contact sheet PNG: a row per shown frame (depth, normal, albedo, ids, motion,
    hit) and a last row with the ray-traced references of ``ctx.frame`` and the flow colour key."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = ctx.tensors
    rows = sheet_frames(ctx.frames)
    hit = ts["hit"]
    lo = float(ts["depth"][hit].min()) if bool(hit.any()) else 0.0
    hi = float(ts["depth"][hit].max()) if bool(hit.any()) else 1.0
    scale = motion_scale(ts["motion"], hit)
    cols = ["depth", "normal", "albedo", "object_id", f"motion (backward, {scale:.2g} px = full colour)", "hit"]
    gt = ctx.ground_truth()
    gbh = ctx.gbuffer().hit[0]
    refs = [(f"1 - AO ({ctx.ao_rays} rays, r={ctx.ao_distance:g})", 1.0 - gt["ao"][0], gbh)]
    if gt["area_shadow"] is not None:
        refs.append((f"area-light visibility ({ctx.area_samples} samples)", gt["area_shadow"][0], gbh))
    if gt["hard_shadow"] is not None:
        refs.append(("hard-shadow visibility", gt["hard_shadow"][0], gbh))
    aspect = ctx.height / ctx.width
    ncol = len(cols)
    fig, axes = plt.subplots(len(rows) + 1, ncol, figsize=(2.6 * ncol, 2.6 * aspect * (len(rows) + 1) + 0.8),
                             squeeze=False)
    for r, t in enumerate(rows):
        h = hit[t]
        imgs = [depth_rgb(ts["depth"][t], h, lo, hi), normal_rgb(ts["normal"][t], h),
                albedo_rgb(ts["albedo"][t], h), ids_rgb(ts["object_id"][t]),
                flow_rgb(ts["motion"][t], h, scale), grey_rgb(h.float(), torch.ones_like(h))]
        for c, (img, name) in enumerate(zip(imgs, cols)):
            ax = axes[r, c]
            ax.imshow(img, interpolation="nearest")
            ax.set_title(name if r == 0 else "", fontsize=7)
            ax.set_xticks([]), ax.set_yticks([])
        axes[r, 0].set_ylabel(f"frame {ctx.start + t}", fontsize=7)
    last = axes[len(rows)]
    for c in range(ncol):
        last[c].set_xticks([]), last[c].set_yticks([])
        last[c].axis("off")
    for c, (name, img, m) in enumerate(refs):
        last[c].axis("on")
        last[c].imshow(grey_rgb(img, m), interpolation="nearest", vmin=0, vmax=1)
        last[c].set_title(name, fontsize=7)
    last[0].set_ylabel(f"frame {ctx.start + ctx.frame}", fontsize=7)
    last[ncol - 1].axis("on")
    last[ncol - 1].imshow(flow_wheel(), interpolation="nearest")
    last[ncol - 1].set_title("motion colour key", fontsize=7)
    fig.suptitle(f"{ctx.scene_name}: {ctx.width}x{ctx.height}, {ctx.frames} frames", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------- built-in sections
def _stats(x: np.ndarray) -> str:
    if x.size == 0:
        return "n/a"
    return (f"mean {x.mean():.3f}, median {np.median(x):.3f}, p95 {np.percentile(x, 95):.3f}, "
            f"max {x.max():.3f}")


@register_section("Sequence", order=10)
def sequence_section(ctx: ReportContext) -> str:
    ts, md, info = ctx.tensors, ctx.metadata, ctx.info
    hit = ts["hit"]
    tris = sum(len(o.mesh.faces) for o in ctx.scene.objects)
    moving = len(ctx.scene.moving_objects)
    rs = np.asarray(info.render_seconds)
    lines = [
        f"- scene: `{ctx.scene_name}` ({len(ctx.scene.objects)} objects, {moving} moving, {tris:,} triangles, "
        f"{len(ctx.scene.lights)} lights)",
        f"- size: {ctx.width}x{ctx.height}, frames: {ctx.frames} (frame {ctx.start} .. {ctx.start + ctx.frames - 1}, "
        f"{float(md['fps']):g} fps), jitter: {md['jitter']}, seed: {md['seed']}",
        f"- file: `{os.path.basename(info.path)}`, {info.bytes / 1e6:.2f} MB "
        f"({info.bytes / ctx.frames / 1e6:.2f} MB per frame)",
        f"- G-buffer render per frame: median {np.median(rs) * 1e3:.0f} ms, max {rs.max() * 1e3:.0f} ms "
        f"({torch.get_num_threads()} torch threads, {ctx.renderer.threads} ray-casting threads); "
        f"whole write {info.total_seconds:.2f} s",
        f"- hit fraction: {float(hit.float().mean()):.3f} (per frame "
        f"{', '.join(f'{float(hit[t].float().mean()):.3f}' for t in range(ctx.frames))})",
    ]
    for key in ("motion", "motion_forward"):
        mag = torch.linalg.vector_norm(ts[key], dim=1, keepdim=True)[hit].numpy()
        lines.append(f"- |{key}| over hit pixels (pixels): {_stats(mag)}")
    lines.append("")
    lines.append("| frame | time (s) | render (ms) | hit fraction | mean abs motion (px) | max abs motion (px) |")
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for t in range(ctx.frames):
        mag = torch.linalg.vector_norm(ts["motion"][t], dim=0, keepdim=True)[hit[t]]
        mean = float(mag.mean()) if mag.numel() else 0.0
        mx = float(mag.max()) if mag.numel() else 0.0
        lines.append(f"| {ctx.start + t} | {float(ts['time'][t]):.4f} | {rs[t] * 1e3:.0f} | "
                     f"{float(hit[t].float().mean()):.3f} | {mean:.3f} | {mx:.3f} |")
    return "\n".join(lines)


@register_section("Contact sheet", order=20)
def contact_sheet_section(ctx: ReportContext) -> str:
    contact_sheet(ctx, os.path.join(ctx.out_dir, "contact_sheet.png"))
    return ("![contact sheet](contact_sheet.png)\n\n"
            "Rows: frames; columns: depth (near bright, background black), world normals (n/2 + 1/2), "
            "albedo (gamma 2.2), object ids, backward motion (hue = direction, saturation = magnitude; "
            "key at the bottom right), hit mask. Bottom row: ray-traced references of one frame "
            "(white = unoccluded / lit).")


@register_section("Ground truth", order=30)
def ground_truth_section(ctx: ReportContext) -> str:
    gt = ctx.ground_truth()
    hit = ctx.gbuffer().hit
    n_hit = int(hit.sum())
    lines = [f"Ray-traced with Embree for frame {ctx.start + ctx.frame} (`data_gen.reference`), "
             f"{n_hit:,} hit pixels.", "",
             "| reference | settings | seconds | rays/s | mean over hit pixels | RMS error bound |",
             "|---|---|---:|---:|---:|---:|"]
    rows = [("ambient occlusion", "ao", f"{ctx.ao_rays} cosine rays, max distance {ctx.ao_distance:g}",
             ctx.ao_rays, f"{0.5 / math.sqrt(ctx.ao_rays):.3f}")]
    if gt["area_shadow"] is not None:
        rows.append(("area-light shadow", "area_shadow", f"{ctx.area_samples} stratified light samples",
                     ctx.area_samples, f"{0.5 / math.sqrt(ctx.area_samples):.3f}"))
    for name in ctx.timings:
        if name.startswith("hard shadow") and gt["hard_shadow"] is not None:
            rows.append((name, "hard_shadow", "1 ray", 1, "exact"))
    for name, key, settings, n, bound in rows:
        sec = ctx.timings.get(name, float("nan"))
        mean = float(gt[key][hit].mean()) if n_hit else 0.0
        rate = n * n_hit / sec if sec > 0 else float("nan")
        lines.append(f"| {name} | {settings} | {sec:.2f} | {rate / 1e6:.2f} M | {mean:.3f} | {bound} |")
    lines.append("")
    lines.append("AO is the fraction of cosine-weighted rays blocked (1 = occluded); shadows are the visible "
                 "fraction of the light (1 = lit); the error bound is the per-pixel RMS bound 0.5/sqrt(n).")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- build
def _save_image(path: str, img: np.ndarray) -> None:
    from PIL import Image
    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    Image.fromarray(a).save(path)


def build_report(ctx: ReportContext, path: str | None = None) -> tuple[str, list[str]]:
    """Run every registered section (after importing :data:`SECTION_MODULES`), write ``report.md``.

    Returns ``(path of report.md, titles of the sections that failed)``.
    """
    for name in SECTION_MODULES:
        importlib.import_module(name)
    path = path or os.path.join(ctx.out_dir, "report.md")
    parts = [f"# tcgen demo report: {ctx.scene_name}", ""]
    failed = []
    for sec in sorted(SECTIONS, key=lambda s: s.order):
        s0 = time.perf_counter()
        try:
            out = sec.fn(ctx)
            if isinstance(out, str):
                out = SectionOutput(out)
            body = out.markdown
            for name, img in out.images.items():
                _save_image(os.path.join(ctx.out_dir, name), img)
                body += f"\n\n![{name}]({name})"
        except Exception as e:  # a failing section is reported, and fails the demo at the end
            failed.append(sec.title)
            body = f"**This section failed:** `{type(e).__name__}: {e}`\n\n```\n{traceback.format_exc()}```"
        ctx.timings[f"section {sec.title}"] = time.perf_counter() - s0
        parts += [f"## {sec.title}", "", body.rstrip(), ""]
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(parts))
    return path, failed


__all__ = [
    "ReportContext", "ReportSection", "SectionOutput", "SECTIONS", "register_section", "SECTION_MODULES",
    "SHEET_FRAMES", "sheet_frames", "contact_sheet", "sequence_section", "contact_sheet_section",
    "ground_truth_section", "build_report",
]
