"""PixelCorrectShadows' settled-pixel skip (``settle``): accuracy held still against the ray-traced truth, and
the cost of a static frame, skip on against skip off, in the same run.

    .venv/bin/python -m benchmarks.shadow_settle            # 640x360, 60 frames, orbit / cornell / sculpture
    .venv/bin/python -m benchmarks.shadow_settle --quick    # 320x180, 24 frames (~40 s)

Writes ``benchmarks/results/shadow_settle[_quick].json`` and ``.png``. One torch thread.

* ``accuracy``: per scene and light of ``benchmarks/shadows.py`` (``scene_and_light``), the camera and the
  scene held at frame 0 (its G-buffer and ``data_gen.reference.hard_shadow`` truth made once), maps of
  1024^2 texels jittered by ``map_jitter(frame)``; every variant updates on the same frame (marked
  ``scene_static=True``) with the same map: ``off`` (``settle=False``, the reference), ``on`` (the
  defaults: rule b, ``settle_frames=8``, rule a off) and variants of the settled test (other streak
  lengths; rule a as well, ``+ tau=...``; rule a alone, ``tau=1/16 only``; another refresh share). Per frame: mean
  ``|f - truth|`` over hit pixels and over the edge band (hit pixels within 2 px of a truth edge),
  the pixels whose output differs from ``off``'s, and the share of hit pixels kept untested
  (``reused``). The tolerance the default must meet (``TOLERANCE``): at every frame, its hit-pixel
  error within ``TOLERANCE`` of ``off``'s (absolute; a pixel is 1 / (hit pixels) of it).
* ``cost``: the ``static`` scene of ``benchmarks/pipeline.py`` (its ``render``: G-buffers and the
  sun's 1024^2 jittered maps), each frame through two ``FramePipeline({"shadows": ...})`` (every skip
  on: the frame is static), ``settle`` on and off, alternating which runs first; the CPU time of
  ``finish`` (the shadows' update; the frame's reprojection taps are made before, as the pipeline's
  cache does), medians from frame ``STEADY`` on, the ratio of medians and the median of per-frame
  ratios; the record's ``reused`` count. Then the scaling with the tested count: on the last
  (settled) history, ``refresh_fraction`` 1 .. 1/64 makes the tested share, and the update's CPU time
  is timed against the tested pixels (``REPEATS`` repeats each, median).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from benchmarks.pipeline import render
from benchmarks.shadows import EDGE_WIDTH, scene_and_light
from tctorch.core.frame import Frame, FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.pipeline import FramePipeline
from tctorch.techniques.shadows import PixelCorrectShadows, map_jitter
from tctorch.utils.metrics import edge_band, mean_abs_error

FULL = dict(width=640, height=360, frames=60, map=1024, scenes=("orbit", "cornell", "sculpture"))
QUICK = dict(width=320, height=180, frames=24, map=1024, scenes=("orbit",))
VARIANTS = {
    "off": dict(settle=False),
    "on": {},  # the defaults: rule b (8 agreeing tests away from an output edge), rule a off
    "k=4": dict(settle_frames=4),
    "k=16": dict(settle_frames=16),
    "+ tau=1/32": dict(settle_distance=1.0 / 32.0),  # rule a as well
    "+ tau=1/16": dict(settle_distance=1.0 / 16.0),
    "+ tau=1/8": dict(settle_distance=1.0 / 8.0),
    "tau=1/16 only": dict(settle_distance=1.0 / 16.0, settle_frames=0),  # rule a alone
    "refresh 1/32": dict(refresh_fraction=1.0 / 32.0),
}
TOLERANCE = 1e-4  # mean |f - truth| over hit pixels: on vs off, per frame (1 pixel in 10,000 flipped)
STEADY = 16  # frames: the pipeline benchmark's steady span starts here (2 x its cache cap)
SCALING = (1.0, 0.5, 0.25, 0.125, 0.0625, 1.0 / 32.0, 1.0 / 64.0)  # refresh shares of the scaling row
REPEATS = 5


def accuracy(name: str, cfg: dict, log) -> dict:
    from data_gen.raycast import Renderer
    from data_gen.reference import hard_shadow

    scene, light = scene_and_light(name)
    renderer = Renderer(scene, threads=2)
    t0 = scene.time(0)
    cam = scene.camera(0, cfg["width"], cfg["height"])
    gb = renderer.render(cam, t0, prev=(cam, t0))
    truth = hard_shadow(renderer, gb, light, t0)
    hit = gb.hit
    band = edge_band(truth, hit, EDGE_WIDTH)
    techs = {v: PixelCorrectShadows(**kw) for v, kw in VARIANTS.items()}
    streams = {v: FrameStream() for v in VARIANTS}
    rows = {v: dict(hit=[], edge=[], differ=[], reused=[], cpu_s=[]) for v in VARIANTS}
    n_hit = int(hit.sum())
    for k in range(cfg["frames"]):
        smap = renderer.shadow_map(light, t0, cfg["map"], jitter=map_jitter(k))
        outs = {}
        for v, tech in techs.items():
            frame = streams[v].next(gb, cam, scene_static=True)
            if frame.previous is not None:
                frame.taps(tech.settings.reproject)
            c0 = time.process_time()
            outs[v] = tech.update(frame, smap)
            r = rows[v]
            r["cpu_s"].append(time.process_time() - c0)
            r["hit"].append(float(mean_abs_error(outs[v], truth, hit)))
            r["edge"].append(float(mean_abs_error(outs[v], truth, band)))
            r["reused"].append(tech.reused / n_hit)
        for v in VARIANTS:
            rows[v]["differ"].append(int((outs[v] != outs["off"]).sum()))
        if k % 10 == 0 or k == cfg["frames"] - 1:
            log(f"[{name}] frame {k}: hit error " + ", ".join(f"{v} {rows[v]['hit'][-1]:.5f}" for v in VARIANTS))
    summary = {}
    for v, r in rows.items():
        dev = [a - b for a, b in zip(r["hit"], rows["off"]["hit"], strict=True)]
        dev_edge = [a - b for a, b in zip(r["edge"], rows["off"]["edge"], strict=True)]
        summary[v] = dict(max_hit_error_minus_off=max(dev, key=abs), max_edge_error_minus_off=max(dev_edge, key=abs),
                          last_hit_error=r["hit"][-1], last_edge_error=r["edge"][-1],
                          max_differ_pixels=max(r["differ"]), reused_last=r["reused"][-1],
                          reused_mean_from_steady=statistics.mean(r["reused"][STEADY:] or r["reused"]),
                          cpu_s_median_from_steady=statistics.median(r["cpu_s"][STEADY:] or r["cpu_s"]),
                          within_tolerance=max(abs(d) for d in dev) <= TOLERANCE)
    return dict(light=type(light).__name__, hit_pixels=n_hit, edge_pixels=int(band.sum()), per_frame=rows,
                summary=summary)


def cost(cfg: dict, log) -> dict:
    frames, _, _ = render("static", dict(width=cfg["width"], height=cfg["height"], frames=cfg["frames"]))
    modes = {"on": dict(settle=True), "off": dict(settle=False)}
    pipes = {m: FramePipeline({"shadows": PixelCorrectShadows(**kw)}) for m, kw in modes.items()}
    cpu = {m: [] for m in modes}
    reused, differ = [], []
    for f, (gb, cam, smap) in enumerate(frames):
        order = list(modes) if f % 2 == 0 else list(reversed(modes))
        outs = {}
        for m in order:
            pipe = pipes[m]
            pipe.begin(gb, cam)
            if pipe.frame.previous is not None:
                pipe.frame.taps(ReprojectSettings())  # the pipeline's cache makes the shared taps first
            c0 = time.process_time()
            outs[m] = pipe.finish(None, {"shadows": (smap,)})["shadows"]
            cpu[m].append(time.process_time() - c0)
        reused.append(pipes["on"].record.reused.get("shadows", 0))
        differ.append(int((outs["on"] != outs["off"]).sum()))
    on, off = (statistics.median(cpu[m][STEADY:]) for m in ("on", "off"))
    ratios = [a / b for a, b in zip(cpu["on"][STEADY:], cpu["off"][STEADY:], strict=True) if b > 0]
    hit = int(frames[-1][0].hit.sum())
    log(f"static: shadows update {on * 1e3:.1f} ms (settle on) vs {off * 1e3:.1f} ms (off), "
        f"reused {statistics.mean(reused[STEADY:]) / hit:.3f} of {hit} hit px")
    # the scaling with the tested count: the settled history of the "on" run, refreshed at several shares
    tech = pipes["on"].techniques["shadows"]
    gb, cam, smap = frames[-1]
    scaling = []
    for share in SCALING:
        times, tested = [], 0
        tech.settings = dataclasses.replace(tech.settings, refresh_fraction=share)
        for _ in range(REPEATS):
            # the same static view again, continuing the settled history (each frame another refresh phase)
            last = tech.history_frame
            frame = Frame(gb, cam, last, last.index + 1, scene_static=True)
            frame.taps(tech.settings.reproject)
            c0 = time.process_time()
            tech.update(frame, smap)
            times.append(time.process_time() - c0)
            tested = hit - tech.reused
        scaling.append(dict(refresh_fraction=share, tested_pixels=tested, cpu_s=statistics.median(times)))
        log(f"  refresh {share:.4f}: tested {tested} px, {statistics.median(times) * 1e3:.2f} ms")
    return dict(frames=len(frames), hit_pixels=hit, cpu_s=cpu, on_cpu_s=on, off_cpu_s=off, ratio_of_medians=on / off,
                median_of_ratios=statistics.median(ratios), reused=reused,
                reused_share_from_steady=statistics.mean(reused[STEADY:]) / hit, max_differ_pixels=max(differ),
                differ_pixels=differ, scaling=scaling)


def plot(result: dict, path) -> None:
    """Per scene: hit-pixel error per frame, settle on / off (and the variants); the static frame's update
    CPU time against the tested pixels."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(result["accuracy"])
    fig, ax = plt.subplots(1, len(scenes) + 1, figsize=(5 * (len(scenes) + 1), 4), squeeze=False)
    for i, name in enumerate(scenes):
        a = ax[0][i]
        for v, r in result["accuracy"][name]["per_frame"].items():
            a.plot(r["hit"], label=v, lw=2.5 if v in ("on", "off") else 1.0)
        a.set_yscale("log"), a.set_xlabel("frame"), a.set_ylabel("mean |f - truth| (hit pixels)")
        a.set_title(f"{name} held still"), a.legend(fontsize=7)
    a = ax[0][-1]
    sc = result["cost"]["scaling"]
    a.plot([x["tested_pixels"] for x in sc], [x["cpu_s"] * 1e3 for x in sc], "o-", label="settle on")
    a.axhline(result["cost"]["off_cpu_s"] * 1e3, ls=":", color="k", label="settle off (every pixel)")
    a.set_xlabel("tested pixels"), a.set_ylabel("update CPU ms (1 thread)")
    a.set_title("static frame: cost against tested pixels"), a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="320x180, 24 frames, orbit only")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = dict(QUICK if args.quick else FULL)

    def log(msg):
        print(msg, flush=True)

    result = dict(command="python -m benchmarks.shadow_settle" + (" --quick" if args.quick else ""), config=cfg,
                  variants=VARIANTS, tolerance=TOLERANCE, steady_from=STEADY, machine=machine_info())
    result["accuracy"] = {name: accuracy(name, cfg, log) for name in cfg["scenes"]}
    result["cost"] = cost(cfg, log)
    ok = all(result["accuracy"][n]["summary"]["on"]["within_tolerance"] for n in cfg["scenes"])
    result["targets"] = {
        "held still: |error(on) - error(off)| <= TOLERANCE at every frame": dict(
            passed=ok, worst=max(abs(result["accuracy"][n]["summary"]["on"]["max_hit_error_minus_off"])
                                 for n in cfg["scenes"])),
        "static frame: the update's CPU time, settle on / off": dict(
            value=result["cost"]["ratio_of_medians"], median_of_ratios=result["cost"]["median_of_ratios"]),
    }
    for name in cfg["scenes"]:
        for v, x in result["accuracy"][name]["summary"].items():
            log(f"{name:9s} {v:15s}: last error {x['last_hit_error']:.5f} (edge {x['last_edge_error']:.4f}), "
                f"max |on - off| error {x['max_hit_error_minus_off']:+.2e}, reused {x['reused_mean_from_steady']:.3f}, "
                f"{x['cpu_s_median_from_steady'] * 1e3:.1f} ms")
    c = result["cost"]
    log(f"static: {c['on_cpu_s'] * 1e3:.1f} ms on, {c['off_cpu_s'] * 1e3:.1f} ms off: "
        f"ratio {c['ratio_of_medians']:.3f} (median of ratios {c['median_of_ratios']:.3f}), "
        f"reused {c['reused_share_from_steady']:.3f}")
    name = "shadow_settle_quick" if args.quick else "shadow_settle"
    log(f"wrote {write_result(name, result)}")
    plot(result, figure_path(name))
    return result


if __name__ == "__main__":
    main()
