"""Soft shadows of an area light: PCSS and temporal light sampling (Scherzer et al. 2009) against ray-traced truth.

    .venv/bin/python -m benchmarks.soft_shadows            # cornell + orbit, 640x360, 64 frames, maps 512
    .venv/bin/python -m benchmarks.soft_shadows --quick    # cornell, 160x90, 16 frames, maps 256 (~1-2 min)

Writes ``benchmarks/results/soft_shadows[_quick].json`` and ``.png``.

Per scene (its ``RectLight``) and motion:

* ``still``: the camera and the scene held at frame 0;
* ``orbit``: the camera follows the scene's path, objects held at time 0;
* ``occluder``: the camera held at frame 0, objects moving;

the methods, each on the same G-buffer, their maps from ``Renderer.area_light_map`` (a perspective
map from a point on the light along its normal, ``--map`` texels square):

* ``PCSS-16``, ``PCSS-32``: :func:`~tctorch.techniques.soft_shadows.pcss` of the map from the light's
  centre (16 + 16 and 32 + 32 taps);
* ``brute 4``, ``brute 16``: the mean hard shadow of 4 / 16 maps per frame, from the strata of the
  light (2 x 2 / 4 x 4) moved by a per-frame Halton(2, 3) shift (no history);
* ``temporal``: :class:`~tctorch.techniques.soft_shadows.TemporalSoftShadows`, one map per frame from
  ``light_sample(frame)`` and the map from the light's centre (its PCSS estimates' source; cached
  by the renderer, so rendered again only on frames where an object moved: those renders are
  counted in its cost); its defaults, so the moving region's PCSS prior has 16 blocker + 8 filter
  taps (``moving_pcss``) while PCSS-16 is the disocclusion start.

Truth: ``data_gen.reference.area_shadow`` with ``--truth-samples`` (256: 16 x 16 strata) stratified
light samples per pixel. The truth dominates the run time (256 rays per pixel: 59 M rays per 640x360
frame), so it is cast at every ``--truth-stride``-th pixel each way only (default 2: a quarter of the
pixels, rows and columns 0, 2, 4, ...; every error is scored on that subset, whose pixel counts the
JSON records) and at a schedule of frames (``EVAL_*``; the stateless methods, which need no
history, run there); the temporal method runs every frame. Errors: RMSE over hit pixels, over the
penumbra (truth strictly between 0 and 1), over the pixels the temporal method found disoccluded in
that frame (orbit) and, for the occluder, over the pixels whose truth changed in the last 2 frames.
Costs per frame: the torch CPU time of each method (one thread, median over the timed frames; the
temporal method's includes its reprojection taps) plus ``maps x`` the median wall time of one map
render (Embree, the renderer's threads): the "per-frame time incl. map render". ``maps`` is 1 for
PCSS, 4 / 16 for brute force and, for the temporal method, 1 plus the fraction of frames after the
first on which the renderer returned a new centre map (0 held still and orbiting, 1 with the
occluder moving). The issue's targets are evaluated under ``targets`` with the numbers that decide
them (the cost target per motion).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import cpu_facts, figure_path, write_result
from tctorch.core.camera import halton
from tctorch.core.frame import FrameStream
from tctorch.techniques.soft_shadows import RectArea, TemporalSoftShadows, light_sample, pcss, sample_visibility
from tctorch.utils.metrics import rmse

CONES = {"cornell": 70.0, "orbit": 55.0}  # degrees: each scene's point maps hold every occluder below the light
CACHE_BYTES = 1 << 30  # the renderer's map cache: still and orbit share every map of their light points
EVAL_ORBIT = (0, 1, 2, 4, 5, 6, 8, 12, 16, 24, 32, 48, 63)  # frames with truth (camera orbiting)
EVAL_OCCLUDER_ENDS = (8, 32, 63)  # each with the two frames before it (the "changed in the last 2 frames" pixels)
EVAL_STILL = (0, 1, 2, 3, 4, 6, 8, 12, 16, 24, 31, 32, 40, 48, 56, 63)  # stateless methods (the truth is one image)
METHODS = ("PCSS-16", "PCSS-32", "brute 4", "brute 16", "temporal")


def brute_uv(frame: int, per_frame: int) -> list[tuple[float, float]]:
    """``per_frame`` (a square) light points of a frame: the strata centres moved by the frame's Halton(2, 3) shift."""
    n = math.isqrt(per_frame)
    su, sv = halton(frame + 1, 2) - 0.5, halton(frame + 1, 3) - 0.5
    return [((i + 0.5 + su) / n, (j + 0.5 + sv) / n) for i in range(n) for j in range(n)]


def cpu_time(fn):
    c0 = time.process_time()
    out = fn()
    return out, time.process_time() - c0


def schedule(motion: str, frames: int) -> list[int]:
    if motion == "still":
        return [k for k in EVAL_STILL if k < frames] + ([frames - 1] if frames - 1 not in EVAL_STILL else [])
    if motion == "orbit":
        return sorted({k for k in EVAL_ORBIT if k < frames} | {frames - 1})
    ends = sorted({min(e, frames - 1) for e in EVAL_OCCLUDER_ENDS if e >= 2} | {frames - 1})
    return sorted({k for e in ends for k in (e - 2, e - 1, e)})


def truth_subset(hit: torch.Tensor, stride: int) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: the hit pixels of rows and columns ``0, stride, 2 stride, ...`` (where truth is cast)."""
    sub = torch.zeros_like(hit)
    sub[..., ::stride, ::stride] = True
    return hit & sub


def run_motion(renderer, scene, rect, motion: str, cfg: dict, log) -> dict:
    from data_gen.reference import area_shadow

    w, h, size, frames = cfg["width"], cfg["height"], cfg["map"], cfg["frames"]
    stride = cfg["truth_stride"]
    cone = CONES.get(scene.name, 70.0)
    light = RectArea.of(rect)
    t0 = scene.time(0)
    evals = set(schedule(motion, frames))
    rows = {m: dict(frame=[], hit=[], penumbra=[], disoccluded=[], changed=[]) for m in METHODS}
    costs = {m: [] for m in METHODS}
    stream = FrameStream()
    tech = TemporalSoftShadows()
    truths: dict[int, torch.Tensor] = {}
    gb_still = truth_still = centre_prev = None
    centre_renders = 0  # frames after the first with a new centre map (something in it moved)
    scored: list[int] = []  # truth pixels scored per evaluated frame
    fresh_px: list[int] = []  # of them, just disoccluded (the temporal method's cache misses; 0 at frame 0)
    for k in range(frames):
        cam_k = scene.camera(0 if motion != "orbit" else k, w, h)
        time_k = scene.time(k) if motion == "occluder" else t0
        time_p = scene.time(k - 1) if motion == "occluder" else t0
        if motion == "still" and gb_still is not None:
            gb = gb_still
        else:
            cam_p = scene.camera(0 if motion != "orbit" else k - 1, w, h)
            gb = renderer.render(cam_k, time_k, prev=(cam_p, time_p))
            gb_still = gb
        frame = stream.next(gb, cam_k, scene_static=motion != "occluder")
        sm = renderer.area_light_map(rect, light_sample(k), time_k, size, cone, moved_since=time_p)
        centre = renderer.area_light_map(rect, (0.5, 0.5), time_k, size, cone)
        centre_renders += int(k > 0 and centre is not centre_prev)
        centre_prev = centre
        out_t, c = cpu_time(lambda frame=frame, sm=sm, centre=centre: tech.update(frame, sm, light, centre))
        costs["temporal"].append(c)
        if k not in evals:
            continue
        sub = truth_subset(gb.hit, stride)
        gb_sub = dataclasses.replace(gb, hit=sub)
        if motion == "still":
            if truth_still is None:
                truth_still = area_shadow(renderer, gb_sub, rect, time_k, samples=cfg["truth_samples"])
            truth = truth_still
        else:
            truth = area_shadow(renderer, gb_sub, rect, time_k, samples=cfg["truth_samples"])
        truths[k] = truth
        scored.append(int(sub.sum()))
        fresh_px.append(int((tech.fresh & sub).sum()) if k > 0 else 0)
        outs = {"temporal": out_t}
        for name in ("PCSS-16", "PCSS-32"):
            outs[name], c = cpu_time(lambda name=name: pcss(gb, centre, light, name).visibility)
            costs[name].append(c)
        for n in (4, 16):
            maps = [renderer.area_light_map(rect, uv, time_k, size, cone) for uv in brute_uv(k, n)]
            outs[f"brute {n}"], c = cpu_time(lambda maps=maps: torch.stack([sample_visibility(gb, m)
                                                                            for m in maps]).mean(0))
            costs[f"brute {n}"].append(c)
        hit = sub
        pen = hit & (truth > 0) & (truth < 1)
        fresh = tech.fresh & hit if k > 0 else None
        changed = None
        if motion == "occluder" and k - 1 in truths and k - 2 in truths:
            changed = hit & (((truth - truths[k - 1]).abs() > 0) | ((truths[k - 1] - truths[k - 2]).abs() > 0))
        for m, f in outs.items():
            r = rows[m]
            r["frame"].append(k)
            r["hit"].append(float(rmse(f, truth, hit)))
            r["penumbra"].append(float(rmse(f, truth, pen)) if bool(pen.any()) else math.nan)
            r["disoccluded"].append(float(rmse(f, truth, fresh)) if fresh is not None and bool(fresh.any())
                                    else math.nan)
            r["changed"].append(float(rmse(f, truth, changed)) if changed is not None and bool(changed.any())
                                else math.nan)
        r = rows["temporal"]
        log(f"  {motion} frame {k}: hit RMSE " + ", ".join(f"{m} {rows[m]['hit'][-1]:.4f}" for m in METHODS)
            + f" | disoccluded px {0 if fresh is None else int(fresh.sum())}"
            + f" | filtered px {int(tech.filtered.sum())}")
    return dict(frames=frames, eval_frames=sorted(evals), errors=rows, scored_pixels=scored,
                disoccluded_pixels=fresh_px,
                image_hit_pixels=int(gb.hit.sum()),
                torch_cpu_s={m: statistics.median(v[1:] or v) for m, v in costs.items()},
                temporal_first_frame_cpu_s=costs["temporal"][0],
                temporal_centre_map_renders_per_frame=centre_renders / max(frames - 1, 1))


def map_render_time(renderer, rect, size, cone, t0, repeats: int = 5) -> float:
    """Median wall seconds of one area-light map render (light points no run uses: nothing is cached)."""
    times = []
    for i in range(repeats):
        w0 = time.perf_counter()
        renderer.area_light_map(rect, (0.123 + 0.1 * i, 0.877 - 0.1 * i), t0, size, cone)
        times.append(time.perf_counter() - w0)
    return statistics.median(times)


def frame_costs(res: dict, map_s: float) -> dict:
    """Per-frame seconds incl. map renders: torch CPU + maps x map render (the temporal method's centre map
    counted on the frames it was rendered again)."""
    maps = {"PCSS-16": 1, "PCSS-32": 1, "brute 4": 4, "brute 16": 16,
            "temporal": 1 + res["temporal_centre_map_renders_per_frame"]}
    return {m: res["torch_cpu_s"][m] + maps[m] * map_s for m in METHODS}


def _at(row: dict, key: str, frame: int) -> float:
    return row[key][row["frame"].index(frame)] if frame in row["frame"] else math.nan


def targets(sres: dict) -> dict:
    out = {}
    per = {m: dict(temporal_s=sres[m]["frame_s"]["temporal"], pcss16_s=sres[m]["frame_s"]["PCSS-16"],
                   ratio=sres[m]["frame_s"]["temporal"] / sres[m]["frame_s"]["PCSS-16"])
           for m in ("still", "orbit", "occluder") if m in sres}
    if per:
        out["cost_after_first_frame_at_most_pcss16"] = dict(ok=all(v["ratio"] <= 1.0 for v in per.values()),
                                                            per_motion=per)
    st = sres.get("still")
    if st:
        e = st["errors"]
        last = e["temporal"]["frame"][-1]
        for f, frac in ((31, 0.5), (last, 1.0 / 3.0)):
            t, p = _at(e["temporal"], "hit", f), _at(e["PCSS-16"], "hit", f)
            out[f"still_rmse_frame_{f}_at_most_{frac:.2f}_pcss16"] = dict(ok=t <= frac * p, temporal=t, pcss16=p,
                                                                         ratio=t / p if p > 0 else math.nan)
    ob = sres.get("orbit")
    if ob:
        e = ob["errors"]
        ratios = {f: t / p for f, t, p in zip(e["temporal"]["frame"], e["temporal"]["hit"], e["PCSS-16"]["hit"])
                  if f > 4 and p > 0}
        worst = max(ratios.values(), default=math.nan)
        out["orbit_rmse_at_most_pcss16_after_frame_4"] = dict(ok=worst <= 1.0, worst_ratio=worst,
                                                              frames_measured=sorted(ratios))
        pairs = [(t, p) for t, p in zip(e["temporal"]["disoccluded"], e["PCSS-16"]["disoccluded"])
                 if math.isfinite(t) and math.isfinite(p)]
        worst_d = max((t / p for t, p in pairs if p > 0), default=math.nan)
        out["disoccluded_first_frame_at_most_pcss16"] = dict(
            ok=bool(pairs) and all(t <= p + 1e-9 for t, p in pairs), worst_ratio=worst_d, frames_measured=len(pairs),
            mean_temporal=statistics.mean(t for t, _ in pairs) if pairs else math.nan,
            mean_pcss16=statistics.mean(p for _, p in pairs) if pairs else math.nan)
    oc = sres.get("occluder")
    if oc:
        e = oc["errors"]
        pairs = [(t, p) for t, p in zip(e["temporal"]["changed"], e["PCSS-16"]["changed"])
                 if math.isfinite(t) and math.isfinite(p)]
        mt = statistics.mean(t for t, _ in pairs) if pairs else math.nan
        mp = statistics.mean(p for _, p in pairs) if pairs else math.nan
        out["occluder_changed_pixels_at_most_pcss16"] = dict(ok=bool(pairs) and mt <= mp, temporal=mt, pcss16=mp,
                                                             frames_measured=len(pairs),
                                                             per_frame=[[t, p] for t, p in pairs])
    return out


def run(args, on_scene=None) -> dict:
    """The benchmark; ``on_scene(result)`` is called after each scene (the partial result, to write it)."""
    from data_gen.raycast import Renderer
    from data_gen.reference import lights_of
    from data_gen.scene import RectLight
    from data_gen.scenes import get_scene

    torch.set_num_threads(1)
    cfg = dict(width=args.width, height=args.height, map=args.map, frames=args.frames, scenes=args.scenes,
               truth_samples=args.truth_samples, truth_stride=args.truth_stride, motions=args.motions)
    result = dict(config=cfg, quick=args.quick, cpu=cpu_facts(), torch_threads=1, scenes={})

    def log(msg):
        print(msg, flush=True)

    for name in args.scenes:
        scene = get_scene(name)
        rect = lights_of(scene, RectLight)[0]
        renderer = Renderer(scene, threads=2)
        renderer.shadow_map_cache_bytes = CACHE_BYTES
        map_s = map_render_time(renderer, rect, args.map, CONES.get(name, 70.0), scene.time(0))
        log(f"{name}: map {args.map}^2 renders in {map_s * 1e3:.1f} ms")
        sres = dict(map_render_s=map_s)
        for motion in args.motions:
            w0 = time.perf_counter()
            sres[motion] = run_motion(renderer, scene, rect, motion, cfg, log)
            sres[motion]["frame_s"] = frame_costs(sres[motion], map_s)
            sres[motion]["wall_s"] = time.perf_counter() - w0
        sres["targets"] = targets(sres)
        result["scenes"][name] = sres
        log(f"{name} targets: " + "; ".join(f"{k} {v['ok']}" for k, v in sres["targets"].items()))
        if on_scene is not None:
            on_scene(result)
    return result


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(result["scenes"])
    motions = result["config"]["motions"]
    fig, axes = plt.subplots(len(scenes), len(motions) + 1, figsize=(4.5 * (len(motions) + 1), 3.6 * len(scenes)),
                             squeeze=False)
    for i, name in enumerate(scenes):
        sres = result["scenes"][name]
        for j, motion in enumerate(motions):
            ax, r = axes[i][j], sres[motion]
            key = "changed" if motion == "occluder" else "hit"
            for m in METHODS:
                ax.plot(r["errors"][m]["frame"], r["errors"][m][key], marker=".", label=m)
            ax.set_title(f"{name} / {motion}: RMSE ({'changed px' if key == 'changed' else 'hit px'})", fontsize=9)
            ax.set_xlabel("frame")
            ax.set_yscale("log")
            if j == 0:
                ax.legend(fontsize=7)
        ax = axes[i][-1]
        st = sres[motions[0]]
        for m in METHODS:
            ax.scatter([st["frame_s"][m] * 1e3], [st["errors"][m]["hit"][-1]], label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("per-frame ms incl. map renders")
        ax.set_ylabel(f"{motions[0]}: last-frame RMSE")
        ax.set_title(f"{name}: error against time", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="cornell only, 160x90, 16 frames, maps 256")
    p.add_argument("--scenes", nargs="+", default=["cornell", "orbit"])
    p.add_argument("--motions", nargs="+", default=["still", "orbit", "occluder"])
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--map", type=int, default=512)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--truth-samples", type=int, default=256)
    p.add_argument("--truth-stride", type=int, default=2, help="truth at every n-th pixel each way (scored there)")
    p.add_argument("--name", default=None, help="results file name (default soft_shadows[_quick])")
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.width, args.height, args.map, args.frames = ["cornell"], 160, 90, 256, 16
        args.truth_stride = 1
    name = args.name or ("soft_shadows_quick" if args.quick else "soft_shadows")
    result = run(args, on_scene=lambda r: write_result(name, r))  # a finished scene is kept if a later one fails
    out = write_result(name, result)
    plot(result, figure_path(name))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
