"""Discrete LOD blending (Scherzer & Wimmer 2008): popping and cost of four ways through a LOD switch.

    .venv/bin/python -m benchmarks.lod            # sculpture_lod and lod_field, 640x360, 120 frames
    .venv/bin/python -m benchmarks.lod --quick    # lod_field only, 256x144, 40 frames (~1 min)

Writes ``benchmarks/results/lod[_quick].json`` and ``.png`` (popping against cost per method).

Scenes (``data_gen.scenes``): ``sculpture_lod`` (the 1.3 M-triangle sculpture with levels of 300 k,
60 k and 12 k triangles; the camera dollies from 2.2 to 14 units and back over the 120 frames) and
``lod_field_lod`` (five blobs of 82 k triangles with levels of 16 k, 3.3 k and 655, at 2 to 16 units;
the camera dollies out and back along the row). Levels are chosen per object and frame by
projected size (``data_gen.lod.plan``, bands of ``DEFAULT_BAND``). Every frame, in the same run, on
the same renders (``data_gen.lod.run_transition``): the hard switch, alpha blending, the
both-LODs dissolve (both buffers rendered every frame) and the alternate-frame dissolve
(``AlternateFrameDissolve``: one buffer rendered per frame, the other reprojected).

Measures, over the frames in which some object is in transition:

* popping: per frame and object in transition, the mean motion-compensated change
  ``|f_t - warp(f_{t-1})|`` (``tctorch.utils.metrics.warped_flicker``; the warp is the core's
  reprojection through the fine buffer's G-buffers, the same for every method) over the object's
  pixels where the warp hits (objects covering at least ``MIN_OBJECT_FRACTION`` of the image); a
  frame's popping is its largest over objects; a method's popping
  the maximum over frames (and the median, beside it);
* error against the both-LODs dissolve: PSNR (peak 1) over the transition region (pixels of
  objects in transition), of the MSE pooled over the transition frames, and the worst frame's;
* cost per frame: wall seconds of its renders (Embree, 2 threads), shading and combination
  (torch, 1 thread), the camera rays traced and the hit pixels shaded; the ratio of each method's
  cost to single-LOD rendering (the hard switch: one render and shading) as the median of the
  per-frame ratios and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import cpu_facts, figure_path, write_result

MIN_OBJECT_FRACTION = 0.005  # an object's popping counts once it covers 0.5% of the image (a few dozen pixels
#                               at the far end of the dolly are all silhouette: the warp's own error there)
COSTS = {  # the parts of each method's per-frame work in RunFrame.seconds
    "hard switch": ("render hard", "shade hard"),
    "alpha blend": ("render fine", "shade fine", "render coarse", "shade coarse", "blend"),
    "both-LODs dissolve": ("render fine", "shade fine", "render coarse", "shade coarse", "combine both"),
    "alternate-frame dissolve": ("render side", "shade side", "alternate update"),
}


def _cost(sec: dict, parts, side_name: str) -> float:
    total = 0.0
    for p in parts:
        p = p.replace("side", side_name)
        # a buffer equal to another was rendered once: its time is the other's
        for alias in (p, p.replace("hard", "fine"), p.replace("hard", "coarse"), p.replace("coarse", "fine")):
            if alias in sec:
                total += sec[alias]
                break
    return total


def run_scene(name: str, lod_scene, frames: int, width: int, height: int, log) -> dict:
    from data_gen.lod import METHODS, LodRenderer, run_transition
    from tctorch.core.reproject import reproject
    from tctorch.utils.metrics import mse, warped_flicker

    w0 = time.perf_counter()
    renderer = LodRenderer(lod_scene, threads=2)
    build_s = time.perf_counter() - w0
    prev = None
    popping = {m: [] for m in METHODS}
    sq = {m: [0.0, 0] for m in METHODS}
    worst = {m: math.inf for m in METHODS}
    cost = {m: [] for m in METHODS}
    rays = {m: [] for m in METHODS}
    shaded = {m: [] for m in METHODS}
    transition_frames = 0
    switches = 0
    last_levels = None
    for f in run_transition(renderer, list(range(frames)), width, height):
        hard = f.plan.hard
        if last_levels is not None:
            switches += sum(1 for i in hard if hard[i] != last_levels[i])
        last_levels = hard
        if f.plan.in_transition and prev is not None and bool(f.region.any()):
            transition_frames += 1
            side = "fine" if f.side == 0 else "coarse"
            ids = f.fine.object_id
            objs = [i for i in range(len(f.plan.t)) if float(f.plan.t[i]) > 0]
            for m in METHODS:
                wp = reproject(prev.outputs[m], f.fine, prev.fine)
                per = []
                for i in objs:
                    v = wp.valid & (ids == i)
                    if int(v.sum()) >= MIN_OBJECT_FRACTION * width * height:
                        per.append(float(warped_flicker(torch.cat([prev.outputs[m], f.outputs[m]]), wp.values, v)))
                if per:
                    popping[m].append(max(per))
                e = mse(f.outputs[m], f.outputs["both-LODs dissolve"], f.region)
                n = int(f.region.sum())
                sq[m][0] += float(e) * n
                sq[m][1] += n
                worst[m] = min(worst[m], float(10 * math.log10(1.0 / max(float(e), 1e-20))))
                cost[m].append(_cost(f.seconds, COSTS[m], side))
                rays[m].append(f.rays[m])
                shaded[m].append(f.shaded[m])
        prev = f
        if f.index % 20 == 0:
            log(f"  {name} frame {f.index}: t = {[round(x, 2) for x in f.plan.t.tolist()]}")
    single = cost["hard switch"]
    out = dict(build_s=build_s, frames=frames, transition_frames=transition_frames, hard_switches=switches,
               triangles={str(i): c.triangles for i, c in lod_scene.chains.items()},
               switch_sizes_px={str(i): s for i, s in lod_scene.switches.items()}, methods={})
    for m in METHODS:
        mse_pooled = sq[m][0] / max(sq[m][1], 1)
        out["methods"][m] = dict(
            popping_max=max(popping[m]) if popping[m] else None,
            popping_median=statistics.median(popping[m]) if popping[m] else None,
            popping_per_frame=popping[m],
            psnr_vs_both_db=(math.inf if mse_pooled == 0 else 10 * math.log10(1.0 / mse_pooled)),
            psnr_vs_both_worst_frame_db=worst[m],
            cost_s_median=statistics.median(cost[m]) if cost[m] else None,
            cost_ratio_median_of_ratios=statistics.median(c / s for c, s in zip(cost[m], single)) if cost[m] else None,
            cost_ratio_of_medians=(statistics.median(cost[m]) / statistics.median(single)) if cost[m] else None,
            rays_per_frame=statistics.median(rays[m]) if rays[m] else None,
            shaded_per_frame=statistics.median(shaded[m]) if shaded[m] else None,
        )
    a, h = out["methods"]["alternate-frame dissolve"], out["methods"]["hard switch"]
    out["targets"] = {
        "popping <= 1/4 of hard switch": dict(
            alternate=a["popping_max"], hard=h["popping_max"],
            ratio=a["popping_max"] / h["popping_max"] if h["popping_max"] else None,
            ok=bool(h["popping_max"] and a["popping_max"] <= 0.25 * h["popping_max"])),
        "cost <= 1.1x single LOD": dict(median_of_ratios=a["cost_ratio_median_of_ratios"],
                                        ratio_of_medians=a["cost_ratio_of_medians"],
                                        both_lods_ratio_of_medians=out["methods"]["both-LODs dissolve"][
                                            "cost_ratio_of_medians"],
                                        ok=bool(a["cost_ratio_of_medians"] is not None
                                                and max(a["cost_ratio_of_medians"],
                                                        a["cost_ratio_median_of_ratios"]) <= 1.1)),
        "PSNR vs both-LODs >= 40 dB": dict(pooled_db=a["psnr_vs_both_db"],
                                           worst_frame_db=a["psnr_vs_both_worst_frame_db"],
                                           ok=bool(a["psnr_vs_both_db"] >= 40.0)),
    }
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(result["scenes"])
    fig, axes = plt.subplots(1, 2 * len(scenes), figsize=(7 * len(scenes), 3.6), squeeze=False)
    for j, name in enumerate(scenes):
        r = result["scenes"][name]
        ax = axes[0][2 * j]
        for m, v in r["methods"].items():
            ax.scatter([v["cost_ratio_of_medians"]], [v["popping_max"]], label=m)
        ax.set_xlabel("per-frame cost / single-LOD (ratio of medians)")
        ax.set_ylabel("popping (max over the transition frames)")
        ax.set_title(f"{name}: popping against cost", fontsize=9)
        ax.legend(fontsize=7)
        ax = axes[0][2 * j + 1]
        for m, v in r["methods"].items():
            ax.plot(v["popping_per_frame"], label=m)
        ax.set_xlabel("transition frame")
        ax.set_ylabel("popping")
        ax.set_title(f"{name}: per-frame popping", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="lod_field only, 256x144, 40 frames")
    p.add_argument("--scenes", nargs="+", default=["sculpture_lod", "lod_field_lod"])
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--frames", type=int, default=120)
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.width, args.height, args.frames = ["lod_field_lod"], 256, 144, 40
    from data_gen import scenes as builtin

    torch.set_num_threads(1)
    result = dict(config=dict(scenes=args.scenes, width=args.width, height=args.height, frames=args.frames),
                  quick=args.quick, cpu=cpu_facts(), torch_threads=1, renderer_threads=2, scenes={})
    for name in args.scenes:
        w0 = time.perf_counter()
        ls = getattr(builtin, name)()
        chain_s = time.perf_counter() - w0
        print(f"{name}: chains ready in {chain_s:.1f} s", flush=True)
        r = run_scene(name, ls, args.frames, args.width, args.height, lambda s: print(s, flush=True))
        r["chain_s"] = chain_s
        result["scenes"][name] = r
        for k, v in r["targets"].items():
            print(f"{name}: {k}: {v}", flush=True)
    name = "lod_quick" if args.quick else "lod"
    out = write_result(name, result)
    plot(result, figure_path(name))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
