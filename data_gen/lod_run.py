"""Running LOD transitions: every method of :mod:`tctorch.techniques.lod` on the same renders, and their measures.

:func:`run_transition` renders a sequence of a :class:`~data_gen.lod.LodScene` with the hard switch,
alpha blending, the both-LODs dissolve and the alternate-frame dissolve; :func:`measure_transitions`
gives their popping, error against the both-LODs dissolve and per-frame cost (used by
``benchmarks/lod.py`` and the report section :mod:`data_gen.report_lod`).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import torch

from tctorch import Camera, GBuffer

from .lod import LodPlan, LodRenderer, LodScene, plan

__all__ = ["AMBIENT", "METHODS", "shade", "RunFrame", "run_transition", "MIN_OBJECT_FRACTION", "COSTS",
           "measure_transitions"]

AMBIENT = 0.15  # the run's ambient term: unlit sides stay visible (and their LOD differences with them)
METHODS = ("hard switch", "alpha blend", "both-LODs dissolve", "alternate-frame dissolve")


def shade(lod_scene: LodScene, gbuffer: GBuffer) -> torch.Tensor:
    """Unshadowed Lambert shading of every light plus an ambient term, clamped to [0, 1]: ``(B, 3, H, W)`` float32."""
    from .shading_model import compose_shading, light_irradiance

    direct = sum(light_irradiance(li, gbuffer.position, gbuffer.normal, gbuffer.hit) for li in lod_scene.scene.lights)
    ao = torch.zeros_like(gbuffer.depth)
    return compose_shading(gbuffer.albedo, direct, ao, AMBIENT, gbuffer.hit).clamp(0.0, 1.0)


@dataclass
class RunFrame:
    """One frame of :func:`run_transition`.

    Fields:
        index: frame number; plan: its :class:`LodPlan`; camera: its camera.
        outputs: ``{method: (1, 3, H, W) float32}`` for :data:`METHODS`.
        region: ``(1, 1, H, W)`` bool, pixels of objects in transition (``t > 0``) in any of the frame's buffers.
        fine, coarse: the fine and coarse buffers' G-buffers (``fine``: the common warp of the popping measure).
        colours: ``{"fine", "coarse"}`` their shading ``(1, 3, H, W)`` (the steady renders of the popping floor).
        seconds: ``{"render fine", "render coarse", "render hard", "shade fine", ..., "combine both", "blend",
            "alternate update"}`` wall seconds (a buffer with the levels of one rendered before it in the
            frame was not rendered again: it has that one's times).
        rays, shaded: ``{method: count}`` camera rays traced and hit pixels shaded for the method this frame.
        side: the buffer the alternate-frame dissolve rendered (``FINE`` 0 / ``COARSE`` 1).
    """

    index: int
    plan: LodPlan
    camera: Camera
    outputs: dict
    region: torch.Tensor
    fine: GBuffer
    coarse: GBuffer
    colours: dict
    seconds: dict
    rays: dict
    shaded: dict
    side: int


def run_transition(lod_renderer: LodRenderer, frames, width: int, height: int, technique=None, extra=None):
    """Render ``frames`` (frame numbers, consecutive) with every method of :data:`METHODS`; yields :class:`RunFrame`.

    Per frame: the fine and (in transition) coarse buffers are rendered and shaded once and shared
    by the baselines; the hard switch's levels are rendered apart where they differ from both;
    the alternate-frame dissolve (``technique``, default a fresh
    :class:`~tctorch.techniques.lod.AlternateFrameDissolve`) is fed the buffer of its side only, and so is
    every technique of ``extra`` (``{method name: AlternateFrameDissolve}``, e.g. other settings; their
    outputs and times are the frame's under those names, on the same frames).
    """
    import time as _time

    from tctorch.core.frame import FrameStream
    from tctorch.techniques.lod import COARSE, FINE, AlternateFrameDissolve, alpha_blend, dissolve_combine, lod_keep

    ls = lod_renderer.lod_scene
    sc = ls.scene
    tech = AlternateFrameDissolve() if technique is None else technique
    extra = dict(extra or {})
    stream = FrameStream()
    n_obj = len(sc.objects)
    for k in frames:
        cam = sc.camera(k, width, height)
        tk = sc.time(k)
        prev = (sc.camera(k - 1, width, height), sc.time(k - 1))
        p = plan(ls, cam, tk)
        sec: dict = {}
        bufs: dict = {}

        def get(name, levels, p=p, cam=cam, tk=tk, prev=prev, sec=sec, bufs=bufs):
            for other, (lv, gb, s) in list(bufs.items()):
                if lv == levels:  # the same levels as a buffer rendered already: rendered once, its times shared
                    bufs[name] = bufs[other]
                    sec[f"render {name}"], sec[f"shade {name}"] = sec[f"render {other}"], sec[f"shade {other}"]
                    return gb, s
            w0 = _time.perf_counter()
            gb = lod_renderer.render(cam, tk, levels, prev=prev)
            sec[f"render {name}"] = _time.perf_counter() - w0
            w0 = _time.perf_counter()
            s = shade(ls, gb)
            sec[f"shade {name}"] = _time.perf_counter() - w0
            bufs[name] = (levels, gb, s)
            return gb, s

        gf, sf = get("fine", p.fine)
        gc, scol = get("coarse", p.coarse)
        gh, sh = get("hard", p.hard)
        t = p.t.to(torch.float32)
        tex = tech.texture
        w0 = _time.perf_counter()
        kf = lod_keep(tex(gf.object_coordinates), gf.object_id, t, FINE)
        kc = lod_keep(tex(gc.object_coordinates), gc.object_id, t, COARSE)
        both = dissolve_combine(sf, kf, gf.depth, scol, kc, gc.depth)
        sec["combine both"] = _time.perf_counter() - w0
        w0 = _time.perf_counter()
        blend = alpha_blend(sf, gf.object_id, scol, gc.object_id, t)
        sec["blend"] = _time.perf_counter() - w0
        side = tech.side_for(k - frames[0]) if p.in_transition else FINE
        ga, sa = (gf, sf) if side == FINE else (gc, scol)
        frame = stream.next(ga, cam)
        w0 = _time.perf_counter()
        alt = tech.update(frame, sa, t, side)
        sec["alternate update"] = _time.perf_counter() - w0
        more = {}
        for name, other in extra.items():
            w0 = _time.perf_counter()
            more[name] = other.update(frame, sa, t, side)
            sec[f"{name} update"] = _time.perf_counter() - w0
        moving = torch.zeros(n_obj + 1, dtype=torch.bool)
        moving[:n_obj] = p.t > 0
        region = torch.zeros_like(gf.hit)
        for g in (gf, gc, gh):
            ids = g.object_id.to(torch.int64)
            region |= moving[torch.where(ids >= 0, ids, torch.full_like(ids, n_obj))]
        n = width * height
        hits = {name: int(b[1].hit.sum()) for name, b in bufs.items()}
        two = bufs["coarse"][1] is not bufs["fine"][1]
        rays = {"hard switch": n, "alpha blend": n * (1 + two), "both-LODs dissolve": n * (1 + two),
                "alternate-frame dissolve": n}
        shaded = {"hard switch": hits["hard"], "alpha blend": hits["fine"] + two * hits["coarse"],
                  "both-LODs dissolve": hits["fine"] + two * hits["coarse"],
                  "alternate-frame dissolve": hits["fine" if side == FINE else "coarse"]}
        outputs = {"hard switch": sh, "alpha blend": blend, "both-LODs dissolve": both, "alternate-frame dissolve": alt}
        for name in extra:
            rays[name], shaded[name], outputs[name] = rays["alternate-frame dissolve"], \
                shaded["alternate-frame dissolve"], more[name]
        yield RunFrame(k, p, cam, outputs, region, gf, gc, {"fine": sf, "coarse": scol}, sec, rays, shaded, side)


MIN_OBJECT_FRACTION = 0.005  # an object's popping counts once it covers 0.5% of the image (a few dozen pixels
#                               at the far end of a dolly are all silhouette: the warp's own error there)
COSTS = {  # the parts of each method's per-frame work in RunFrame.seconds ("side": the alternate's buffer)
    "hard switch": ("render hard", "shade hard"),
    "alpha blend": ("render fine", "shade fine", "render coarse", "shade coarse", "blend"),
    "both-LODs dissolve": ("render fine", "shade fine", "render coarse", "shade coarse", "combine both"),
    "alternate-frame dissolve": ("render side", "shade side", "alternate update"),
}  # a technique of ``extra``: ("render side", "shade side", "<name> update")


def _steady(lod_renderer: LodRenderer, prev: RunFrame, levels: dict) -> torch.Tensor:
    """``prev``'s frame shaded at ``levels`` (its own buffer where one has those levels, else rendered now)."""
    if levels == prev.plan.fine:
        return prev.colours["fine"]
    if levels == prev.plan.coarse:
        return prev.colours["coarse"]
    sc = lod_renderer.lod_scene.scene
    gb = lod_renderer.render(prev.camera, sc.time(prev.index), levels)
    return shade(lod_renderer.lod_scene, gb)


def measure_transitions(lod_renderer: LodRenderer, frames, width: int, height: int, technique=None, log=None,
                        keep=None, extra=None) -> dict:
    """Popping, error against the both-LODs dissolve and cost of every method over a run (:func:`run_transition`).

    Over the frames in which some object is in transition (and visible):

    * popping: per frame and object in transition covering at least :data:`MIN_OBJECT_FRACTION` of the
      image, the mean motion-compensated change ``|f_t - warp(f_{t-1})|`` (:func:`tctorch.utils.metrics.
      warped_flicker`; the warp: the core's reprojection through the fine buffers' G-buffers, the same
      for every method) over its pixels where the warp hits; a frame's popping is the largest over
      objects; ``popping_max`` the maximum over frames, ``popping_median`` their median;
    * the floor of that measure: the same change of a render that does not switch (both frames of the
      pair at this frame's fine levels, and again at its coarse levels: the previous frame rendered at
      those levels where its own buffers have others; per object the smaller of the two;
      ``floor_per_frame``: per frame the largest over the objects); ``popping_excess``: per frame the
      largest over objects of a method's change minus that floor (``_max``, ``_median``, ``_per_frame``):
      the change the method adds to what resampling the content alone gives; ``steady_warp_rmse``
      (``fine``, ``coarse``): the RMS error, over the transition region where the warp hits, of last
      frame's steady render warped onto this frame's (pooled over the frames): the error any reuse of
      last frame's shading starts from;
    * ``psnr_vs_both_db``: PSNR (peak 1) against the both-LODs dissolve over the transition region, of
      the MSE pooled over the frames (pixel-weighted); ``psnr_vs_both_worst_frame_db`` the worst frame's;
    * cost: per frame the wall seconds of the method's parts (:data:`COSTS`), its ratio to the hard
      switch's (single-LOD rendering) as the median of per-frame ratios and the ratio of medians;
      camera rays traced and hit pixels shaded (medians); ``seconds_median``: the median of every part
      (``render side`` / ``shade side``: the alternate-frame dissolve's buffer of the frame);

    ``extra``: as :func:`run_transition` (measured as methods of their own). ``keep``: optional frame
    number whose :class:`RunFrame` is returned under ``"kept"``. Returns a dict (JSON-ready but for
    ``"kept"``).
    """
    from tctorch.core.reproject import fetch, reprojection_taps
    from tctorch.utils.metrics import mse, warped_flicker

    frames = list(frames)
    methods = METHODS + tuple(extra or {})
    costs = dict(COSTS, **{m: ("render side", "shade side", f"{m} update") for m in (extra or {})})
    prev = None
    popping = {m: [] for m in methods}
    excess = {m: [] for m in methods}
    floor = []
    warp_sq = ([0.0, 0], [0.0, 0])  # fine, coarse: squared error of the common warp of a steady render
    sq = {m: [0.0, 0] for m in methods}
    worst = {m: math.inf for m in methods}
    cost = {m: [] for m in methods}
    parts: dict = {}  # wall seconds of every part of the frames in transition (RunFrame.seconds)
    rays = {m: [] for m in methods}
    shaded = {m: [] for m in methods}
    transition_frames = switches = 0
    last, kept = None, None
    for f in run_transition(lod_renderer, frames, width, height, technique, extra):
        if f.index == keep:
            kept = f
        if last is not None:
            switches += sum(1 for i in f.plan.hard if f.plan.hard[i] != last[i])
        last = f.plan.hard
        if f.plan.in_transition and prev is not None and bool(f.region.any()):
            transition_frames += 1
            side = "fine" if f.side == 0 else "coarse"
            ids = f.fine.object_id
            objs = [i for i in range(len(f.plan.t)) if float(f.plan.t[i]) > 0]
            taps = reprojection_taps(f.fine, prev.fine)  # the common warp of every method's popping
            n = int(f.region.sum())
            steady = []  # (previous, current) shading of the pair at fixed levels
            for name, levels in (("fine", f.plan.fine), ("coarse", f.plan.coarse)):
                before = _steady(lod_renderer, prev, levels)
                steady.append((torch.cat([before, f.colours[name]]), fetch(before, taps)))
            masks = [v for v in (taps.valid & (ids == i) for i in objs)
                     if int(v.sum()) >= MIN_OBJECT_FRACTION * width * height]
            base = [min(float(warped_flicker(pair, warped, v)) for pair, warped in steady) for v in masks]
            for (pair, warped), acc in zip(steady, warp_sq):  # what any reuse of last frame's render starts from
                hit = taps.valid & f.region
                acc[0] += float((warped - pair[1:]).pow(2).mean(1, keepdim=True)[hit].sum())
                acc[1] += int(hit.sum())
            for m in methods:
                warped = fetch(prev.outputs[m], taps)
                pair = torch.cat([prev.outputs[m], f.outputs[m]])
                per = [float(warped_flicker(pair, warped, v)) for v in masks]
                if per:
                    popping[m].append(max(per))
                    excess[m].append(max(x - b for x, b in zip(per, base)))
                e = float(mse(f.outputs[m], f.outputs["both-LODs dissolve"], f.region))
                sq[m][0] += e * n
                sq[m][1] += n
                worst[m] = min(worst[m], 10 * math.log10(1.0 / max(e, 1e-20)))
                cost[m].append(sum(f.seconds[p.replace("side", side)] for p in costs[m]))
                rays[m].append(f.rays[m])
                shaded[m].append(f.shaded[m])
            if base:
                floor.append(max(base))
            for p, x in f.seconds.items():
                parts.setdefault(p, []).append(x)
            for p in ("render", "shade"):
                parts.setdefault(f"{p} side", []).append(f.seconds[f"{p} {side}"])
        prev = f
        if log is not None and f.index % 20 == 0:
            log(f"frame {f.index}: t = {[round(x, 2) for x in f.plan.t.tolist()]}")
    single = cost["hard switch"]
    ls = lod_renderer.lod_scene
    med = statistics.median
    out = dict(frames=len(frames), transition_frames=transition_frames, hard_switches=switches,
               triangles={str(i): c.triangles for i, c in ls.chains.items()},
               switch_sizes_px={str(i): s for i, s in ls.switches.items()}, band=ls.band,
               floor_per_frame=floor, floor_median=med(floor) if floor else None,
               seconds_median={p: med(x) for p, x in parts.items()},
               steady_warp_rmse={k: math.sqrt(a / b) if b else None for k, (a, b) in zip(("fine", "coarse"), warp_sq)},
               methods={})
    for m in methods:
        mse_pooled = sq[m][0] / max(sq[m][1], 1)
        out["methods"][m] = dict(
            popping_max=max(popping[m]) if popping[m] else None,
            popping_median=med(popping[m]) if popping[m] else None,
            popping_per_frame=popping[m],
            popping_excess_max=max(excess[m]) if excess[m] else None,
            popping_excess_median=med(excess[m]) if excess[m] else None,
            popping_excess_per_frame=excess[m],
            psnr_vs_both_db=math.inf if mse_pooled == 0 else 10 * math.log10(1.0 / mse_pooled),
            psnr_vs_both_worst_frame_db=worst[m],
            cost_s_median=med(cost[m]) if cost[m] else None,
            cost_ratio_median_of_ratios=med(c / s for c, s in zip(cost[m], single)) if cost[m] else None,
            cost_ratio_of_medians=med(cost[m]) / med(single) if cost[m] else None,
            rays_per_frame=med(rays[m]) if rays[m] else None,
            shaded_per_frame=med(shaded[m]) if shaded[m] else None,
        )
    if keep is not None:
        out["kept"] = kept
    return out
