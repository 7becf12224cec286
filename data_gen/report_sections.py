"""Technique sections of the demo report: reprojection cache, ambient occlusion, stereo.

Each section runs a tctorch technique on the demo's own frames (``ReportContext.gbuffer(t)`` and
``ReportContext.camera(t)``) and reports figures measured in this run; images are saved next to
``report.md`` (see :mod:`data_gen.report`). :mod:`data_gen.report` imports this module, which
registers the sections (:mod:`data_gen.report_registry`); this module does not import the report.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from tctorch import FrameStream, ReprojectionCache
from tctorch.core.accumulate import DEFAULT_ALPHA, AccumulateSettings, equivalent_samples
from tctorch.techniques.multipass import (
    MultipassSettings,
    error_image,
    hit_mask_image,
    shade_view,
    stereo,
    stereo_camera,
)
from tctorch.techniques.ssao import ssao
from tctorch.techniques.tssao import TemporalSSAO
from tctorch.utils.metrics import psnr, rmse
from tctorch.utils.shading import ExpensiveShader, lambert

from .report_context import ReportContext
from .report_images import grey_rgb
from .report_registry import SectionOutput, register_section

NOISE_SIGMA = 0.25  # std of the Gaussian noise of the 1-sample shading (as examples/reproject_cache.py)
NOISE_SEED = 0  # generator seed of that noise: the section is reproducible
SUN = (0.4, 1.0, 0.3)  # world direction toward the directional light of the Lambert shading
SSAO_SAMPLES = 32  # samples per pixel of the single-frame SSAO
STEREO_BASELINE = 0.25  # eye separation, world units (examples/stereo.py)
STEREO_OCTAVES = 12  # fbm octaves of the expensive shader (its cost; ExpensiveShader's default)
GAMMA = 2.2  # display encoding of linear images
SEPARATOR_PX = 2  # white gap between side-by-side panels


def _rgb(image: torch.Tensor, linear: bool = True) -> np.ndarray:
    """``(1, C, H, W)`` in [0, 1] (C = 1 or 3) -> ``(H, W, 3)`` float in [0, 1] for display."""
    x = image[0].detach().float().clamp(0.0, 1.0)
    if linear:
        x = x ** (1.0 / GAMMA)
    return x.expand(3, -1, -1).permute(1, 2, 0).numpy()


def _side_by_side(*panels: np.ndarray) -> np.ndarray:
    """Panels ``(H, W, 3)`` of equal height, joined left to right with a white gap."""
    h = panels[0].shape[0]
    gap = np.ones((h, SEPARATOR_PX, 3))
    out = [panels[0]]
    for p in panels[1:]:
        out += [gap, p]
    return np.concatenate(out, 1)


def _frames(ctx: ReportContext):
    """``(t, camera, gbuffer)`` of every sequence frame (G-buffers cached in ``ctx``)."""
    return [(t, ctx.camera(t), ctx.gbuffer(t)) for t in range(ctx.frames)]


def _fmt(x: float, spec: str = ".4f") -> str:
    return format(x, spec) if math.isfinite(x) else "n/a"


# ------------------------------------------------------------------------- reprojection cache
@register_section("Reprojection cache", order=40)
def reprojection_cache_section(ctx: ReportContext) -> SectionOutput:
    gen = torch.Generator().manual_seed(NOISE_SEED)
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=DEFAULT_ALPHA))
    stream = FrameStream()
    lines = ["`tctorch.core.cache.ReprojectionCache` over the sequence: a 1-sample shading (Lambert, one "
             f"directional light, + Gaussian noise sigma {NOISE_SIGMA:g}) accumulated with the exact motion "
             f"vectors, alpha {DEFAULT_ALPHA:g} "
             f"(N_alpha = {equivalent_samples(DEFAULT_ALPHA):.0f} equivalent samples). "
             "RMSE over hit pixels against the noise-free shading.", "",
             "| frame | history hit rate | RMSE noisy | RMSE accumulated | update (ms) |", "|---:|---:|---:|---:|---:|"]
    rows, seconds = [], 0.0
    for t, camera, gb in _frames(ctx):
        clean = lambert(gb.normal, gb.albedo, light_dir=SUN, hit=gb.hit)
        noisy = torch.where(gb.hit, clean + NOISE_SIGMA * torch.randn(clean.shape, generator=gen), clean)
        s = time.perf_counter()
        acc = cache.update(stream.next(gb, camera), noisy)
        dt = time.perf_counter() - s
        seconds += dt
        n_hit = gb.hit.sum().clamp_min(1)
        hit_rate = float((cache.valid & gb.hit).sum() / n_hit)
        rows.append((hit_rate, float(rmse(noisy, clean, gb.hit)), float(rmse(acc, clean, gb.hit))))
        lines.append(f"| {ctx.start + t} | {hit_rate:.3f} | {rows[-1][1]:.4f} | {rows[-1][2]:.4f} | {dt * 1e3:.0f} |")
    r = np.asarray(rows)
    lines += ["", f"- last frame: RMSE noisy {r[-1, 1]:.4f}, accumulated {r[-1, 2]:.4f} "
              f"(ratio {r[-1, 1] / max(r[-1, 2], 1e-12):.2f}; sqrt(N_alpha) = "
              f"{math.sqrt(equivalent_samples(DEFAULT_ALPHA)):.2f} is the bound where the history holds "
              "long enough); mean history hit rate from the second frame on "
              f"{_fmt(float(r[1:, 0].mean()) if len(r) > 1 else math.nan, '.3f')}",
              f"- cache update: {seconds * 1e3 / len(rows):.0f} ms per frame",
              "", "Image: miss mask of the last frame (white = history rejected, grey = hit, black = "
              "background), accumulated, noisy."]
    hit = gb.hit[0, 0].numpy()
    miss = (gb.hit & ~cache.valid)[0, 0].numpy()
    mask = np.repeat(np.where(miss, 1.0, np.where(hit, 0.35, 0.0))[..., None], 3, -1)
    ctx.cache["report_sections.reprojection"] = dict(noisy=r[:, 1], accumulated=r[:, 2], hit_rate=r[:, 0])
    return SectionOutput("\n".join(lines), images={
        "reprojection_cache.png": _side_by_side(mask, _rgb(acc), _rgb(noisy))})


# -------------------------------------------------------------------------- ambient occlusion
@register_section("Ambient occlusion", order=50)
def ambient_occlusion_section(ctx: ReportContext) -> SectionOutput:
    gt = ctx.ground_truth()["ao"]
    gb, cam = ctx.gbuffer(), ctx.camera()
    hit = gb.hit
    s = time.perf_counter()
    single = ssao(gb.depth, cam, gb.geometric_normal, samples=SSAO_SAMPLES, radius=ctx.ao_distance,
                  frame=ctx.frame)
    t_ssao = time.perf_counter() - s
    tssao, stream = TemporalSSAO(radius=ctx.ao_distance), FrameStream()
    times, temporal = [], None
    for _, camera, g in _frames(ctx)[:ctx.frame + 1]:  # accumulate up to the reference frame
        frame = stream.next(g, camera)
        s = time.perf_counter()
        temporal = tssao.update(frame)
        times.append(time.perf_counter() - s)
    e_ssao = float(rmse(single, gt, hit))
    e_tssao = float(rmse(temporal, gt, hit))
    n = float(tssao.samples[hit].mean()) if bool(hit.any()) else 0.0
    lines = [f"Against the ray-traced AO of frame {ctx.start + ctx.frame} ({ctx.ao_rays} rays, max distance "
             f"{ctx.ao_distance:g}; its own RMS noise <= {0.5 / math.sqrt(ctx.ao_rays):.3f}); SSAO radius = that "
             "max distance, geometric normals; RMSE over hit pixels.", "",
             "| method | RMSE vs ray traced | time (ms) |", "|---|---:|---:|",
             f"| `ssao`, {SSAO_SAMPLES} samples | {e_ssao:.4f} | {t_ssao * 1e3:.0f} |",
             f"| `TemporalSSAO`, {tssao.settings.samples} samples/frame, {len(times)} frames "
             f"(mean n = {n:.0f} at the reference frame) | {e_tssao:.4f} | {np.median(times) * 1e3:.0f} per frame "
             f"(median) |",
             "", "Image: SSAO, temporal SSAO, ray traced (1 - AO: white = open)."]
    panels = [grey_rgb(1.0 - x[0], hit[0]) for x in (single, temporal, gt)]
    ctx.cache["report_sections.ao"] = dict(ssao=e_ssao, tssao=e_tssao)
    return SectionOutput("\n".join(lines), images={"ambient_occlusion.png": _side_by_side(*panels)})


# ------------------------------------------------------------------------------------- stereo
@register_section("Stereo", order=60)
def stereo_section(ctx: ReportContext) -> SectionOutput:
    t = ctx.time()
    left, gl = ctx.camera(), ctx.gbuffer()
    right = stereo_camera(left, STEREO_BASELINE)
    gr = ctx.renderer.render(right, t, prev=(left, t))
    shader = ExpensiveShader(octaves=STEREO_OCTAVES)
    s = time.perf_counter()
    shade_view(shader, gl, left)
    t_left = time.perf_counter() - s
    s = time.perf_counter()
    brute = shade_view(shader, gr, right)
    t_right = time.perf_counter() - s
    lines = [f"`tctorch.techniques.multipass.stereo` on frame {ctx.start + ctx.frame}: "
             f"right eye {STEREO_BASELINE:g} world units "
             f"along view x, built from the left eye's shading ({STEREO_OCTAVES}-octave fbm x Lambert + "
             "Blinn-Phong); PSNR over the right eye's hit pixels against shading it from scratch; cost = "
             "stereo pair / two brute-force eyes.", "",
             "| mode | hit rate | PSNR vs brute force (dB) | time (ms) | cost ratio |", "|---|---:|---:|---:|---:|"]
    images = {}
    out = {}
    for mode in ("full", "split"):
        s = time.perf_counter()
        r = stereo(shader, gl, gr, left, right, MultipassSettings(mode=mode))
        dt = time.perf_counter() - s
        p = float(psnr(r.right, brute, mask=gr.hit, data_range=1.0))
        ratio = dt / max(t_left + t_right, 1e-12)
        out[mode] = dict(hit_rate=r.hit_rate, psnr=p, ratio=ratio)
        lines.append(f"| {mode} | {r.hit_rate:.3f} | {_fmt(p, '.1f')} | {dt * 1e3:.0f} | {ratio:.2f} |")
        if mode == "split":
            images["stereo.png"] = _side_by_side(_rgb(hit_mask_image(r.valid, gr.hit), linear=False),
                                                 _rgb(error_image(r.right, brute), linear=False))
    lines += ["", f"- brute force: left eye {t_left * 1e3:.0f} ms, right eye {t_right * 1e3:.0f} ms",
              "", "Image (split mode): hit/miss mask (green = fetched from the left eye, red = reshaded, "
              "black = background) and |cached - brute force| x 8."]
    ctx.cache["report_sections.stereo"] = out
    return SectionOutput("\n".join(lines), images=images)


__all__ = [
    "NOISE_SIGMA", "NOISE_SEED", "SUN", "SSAO_SAMPLES", "STEREO_BASELINE", "STEREO_OCTAVES", "GAMMA",
    "SEPARATOR_PX", "reprojection_cache_section", "ambient_occlusion_section", "stereo_section",
]
