"""Discrete LOD blending (Scherzer & Wimmer 2008): popping and cost of four ways through a LOD switch.

    .venv/bin/python -m benchmarks.lod            # sculpture_lod and lod_field, 640x360, 120 frames
    .venv/bin/python -m benchmarks.lod --quick    # lod_field only, 256x144, 40 frames (~1 min)

Writes ``benchmarks/results/lod[_quick].json`` and ``.png`` (popping against cost per method).

Scenes (``data_gen.scenes``): ``sculpture_lod`` (the 1.3 M-triangle sculpture with levels of 300 k,
60 k and 12 k triangles; the camera dollies from 2.2 to 14 units and back over the 120 frames) and
``lod_field_lod`` (five blobs of 82 k triangles with levels of 16 k, 3.3 k and 655, at 2 to 16 units;
the camera dollies out and back along the row). Levels are chosen per object and frame by
projected size (``data_gen.lod.plan``, bands of ``DEFAULT_BAND``). Every frame, in the same run, on
the same renders (``data_gen.lod_run.run_transition``): the hard switch, alpha blending, the
both-LODs dissolve (both buffers rendered every frame) and the alternate-frame dissolve
(``AlternateFrameDissolve``: one buffer rendered per frame, the other reprojected).

The alternate-frame dissolve runs twice on the same frames: with its default taps (bilinear colour)
and with nearest taps (``NEAREST``).

Measures (``data_gen.lod_run.measure_transitions``, over the frames in which some object is in
transition): popping (per frame the largest, over the objects in transition, mean motion-compensated
change ``|f_t - warp(f_{t-1})|`` of ``tctorch.utils.metrics.warped_flicker`` through one common warp;
its maximum over the frames), the same above its floor (minus the change of a render that does not
switch: the frame pair at fixed levels), PSNR against the both-LODs dissolve over the transition region, and
per-frame cost: wall seconds of the renders (Embree, 2 threads), shading and combination (torch, 1
thread), camera rays and shaded pixels; each method's cost against single-LOD rendering (the hard
switch: one render and shading), as the median of per-frame ratios and the ratio of medians.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from benchmarks.common import cpu_facts, figure_path, write_result

NEAREST = "alternate-frame dissolve (nearest taps)"  # the same scheme reading the other buffer with nearest taps


def run_scene(name: str, lod_scene, frames: int, width: int, height: int, log) -> dict:
    from data_gen.lod import LodRenderer
    from data_gen.lod_run import measure_transitions
    from tctorch.core.reproject import ReprojectSettings
    from tctorch.techniques.lod import LOD_DEPTH_TOLERANCE, AlternateFrameDissolve

    w0 = time.perf_counter()
    renderer = LodRenderer(lod_scene, threads=2)
    build_s = time.perf_counter() - w0
    nearest = AlternateFrameDissolve(reproject=ReprojectSettings(filter="nearest", normal=False,
                                                                 depth_tolerance=LOD_DEPTH_TOLERANCE))
    out = measure_transitions(renderer, range(frames), width, height, log=lambda s: log(f"  {name} {s}"),
                              extra={NEAREST: nearest})
    out["build_s"] = build_s
    a, h = out["methods"]["alternate-frame dissolve"], out["methods"]["hard switch"]
    both, near = out["methods"]["both-LODs dissolve"], out["methods"][NEAREST]
    out["targets"] = {
        "popping <= 1/4 of hard switch": dict(
            alternate=a["popping_max"], hard=h["popping_max"], both_lods=both["popping_max"],
            ratio=a["popping_max"] / h["popping_max"] if h["popping_max"] else None,
            both_lods_ratio=both["popping_max"] / h["popping_max"] if h["popping_max"] else None,
            floor_median=out["floor_median"],  # the change of a render that does not switch
            ok=bool(h["popping_max"] and a["popping_max"] <= 0.25 * h["popping_max"])),
        "popping above the floor <= 1/4 of hard switch's": dict(
            alternate=a["popping_excess_max"], hard=h["popping_excess_max"], both_lods=both["popping_excess_max"],
            ratio=a["popping_excess_max"] / h["popping_excess_max"] if h["popping_excess_max"] else None,
            both_lods_ratio=both["popping_excess_max"] / h["popping_excess_max"] if h["popping_excess_max"] else None,
            ok=bool(h["popping_excess_max"] and a["popping_excess_max"] <= 0.25 * h["popping_excess_max"])),
        "cost <= 1.1x single LOD": dict(median_of_ratios=a["cost_ratio_median_of_ratios"],
                                        ratio_of_medians=a["cost_ratio_of_medians"],
                                        both_lods_ratio_of_medians=both["cost_ratio_of_medians"],
                                        nearest_taps=dict(median_of_ratios=near["cost_ratio_median_of_ratios"],
                                                          ratio_of_medians=near["cost_ratio_of_medians"]),
                                        ok=bool(a["cost_ratio_of_medians"] is not None
                                                and max(a["cost_ratio_of_medians"],
                                                        a["cost_ratio_median_of_ratios"]) <= 1.1)),
        "PSNR vs both-LODs >= 40 dB": dict(pooled_db=a["psnr_vs_both_db"],
                                           worst_frame_db=a["psnr_vs_both_worst_frame_db"],
                                           nearest_taps_db=near["psnr_vs_both_db"],
                                           hard_switch_db=h["psnr_vs_both_db"],
                                           steady_warp_rmse=out["steady_warp_rmse"],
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
            ax.scatter([v["cost_ratio_of_medians"]], [v["popping_excess_max"]], label=m)
        ax.set_xlabel("per-frame cost / single-LOD (ratio of medians)")
        ax.set_ylabel("popping above the floor (max over the transition frames)")
        ax.set_title(f"{name}: popping against cost", fontsize=9)
        ax.legend(fontsize=7)
        ax = axes[0][2 * j + 1]
        for m, v in r["methods"].items():
            ax.plot(v["popping_per_frame"], label=m)
        ax.plot(r["floor_per_frame"], "k:", label="floor (no switch)")
        ax.legend(fontsize=6)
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
