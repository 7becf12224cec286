"""Shadow maps and pixel-correct shadows (Scherzer et al. 2007) against the ray-traced truth.

    .venv/bin/python -m benchmarks.shadows --jobs 2   # orbit, cornell, sculpture; 640x360, the scenes in 2 processes
    .venv/bin/python -m benchmarks.shadows --quick    # orbit, 160x90, 12 frames, maps 256 / 1024 (~1 min)

Writes ``benchmarks/results/shadows[_quick].json`` and ``.png``.

Per scene (orbit: its sun; cornell: a spot light at its area light's centre, pointing down;
sculpture: its sun) and per motion:

* ``still``: the camera and the scene held at frame 0 for ``frames`` frames;
* ``orbit``: the camera follows the scene's path, objects held at time 0;
* ``occluder``: the camera held at frame 0, objects moving (``occluder_frames`` frames);

the methods, each on the same G-buffer and the same light view (fitted to the scene's bounding
sphere at time 0, ``Renderer.shadow_map``):

* ``plain N``: the nearest-texel test of an unjittered N^2 map (in the occluder motion, where every
  frame needs a new map, the test of the pixel-correct method's jittered map: one render per frame;
  ``plain 4N`` in still and orbit only: a 4N^2 map per moving frame is beyond this benchmark's time);
* ``pcf3 N``: 3x3 bilinear PCF of the same map;
* ``plain N jittered`` (still, orbit): the nearest-texel test of the jittered map pixel-correct
  uses (one test of another sampling of the same light view: how far two single tests differ);
* ``pixel-correct N``: ``PixelCorrectShadows(update="ema")`` (the paper's update) on a map jittered
  by ``map_jitter(frame)``; ``pixel-correct weighted N``: the same with ``update="weighted"``,
  ``exponent_still=16`` (the confidence-weighted mean); ``pixel-correct nearest N``: the default
  ``update="nearest"`` (the nearest map sample seen so far).

Errors against ``data_gen.reference.hard_shadow`` (exact, one ray per pixel), per frame: mean
``|f - truth|`` over the edge band (hit pixels within 2 px of a truth shadow edge) and over all hit
pixels, the misclassified fraction ``round(f) != truth`` in the band, and, for the occluder motion,
the error over the pixels whose truth changed in the last 2 frames. Flicker: mean ``|f_t - f_{t-1}|``
over hit pixels on the still camera. Costs: the map render (wall time of the first render of the
unjittered maps, Embree with the renderer's threads; they stay cached), and per frame the process
CPU time of the test (plain, PCF) and of the pixel-correct update (test + confidence + history
fetch + blend + moving-occluder test) with one torch thread, median over frames; the reprojection
taps, shared by every technique of a frame, are timed apart. Held still, the unjittered maps'
tests PCF and plain 4N see the same inputs every frame: they run on the first ``STILL_REPEATS``
frames (their cost medians) and their output stands for the later frames; plain N runs every
frame, so that its cost and pixel-correct's come from the same frames (the cost target quotes
the ratio of the medians and the median of the per-frame ratios). A
sweep of the still exponent ``m`` of the paper's update (30 frames) on the first scene's still
motion shows what it can reach. The issue's targets are evaluated per scene and variant under
``targets`` (each with the numbers that decide it). ``--jobs 2`` runs the scenes in two
processes (the figures are the same; the CPU times are per process).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import cpu_facts, figure_path, write_result
from tctorch.core.frame import FrameStream
from tctorch.techniques.shadows import PixelCorrectSettings, PixelCorrectShadows, map_jitter, shadow_test
from tctorch.utils.metrics import edge_band, mean_abs_error, misclassified_fraction, temporal_flicker

EDGE_WIDTH = 2  # px: the edge band of the issue (hit pixels within 2 px of a truth shadow edge)
CORNELL_CONE = 70.0  # degrees: the spot standing in for cornell's area light covers the floor and the lower walls
CACHE_BYTES = 1 << 30  # the renderer's map cache: every jittered map of the still/orbit runs stays
M_SWEEP = (2.0, 4.0, 8.0, 16.0, 32.0)  # still exponents of the paper's update tried on the first scene's still motion
STILL_REPEATS = 5  # held still, the unjittered maps' tests (the same inputs every frame) run this many times
SWEEP_FRAMES = 30  # frames of each sweep run (the convergence horizon)
WEIGHTED = dict(update="weighted", exponent_still=16.0)  # the confidence-weighted variant compared
NEAREST = dict(update="nearest")  # the nearest-sample variant compared (the default)
PAPER = dict(update="ema")  # Scherzer et al.'s update
KINDS = ("pixel-correct", "pixel-correct weighted", "pixel-correct nearest")  # the variants the targets judge


def scene_and_light(name: str):
    from data_gen.scene import SpotLight
    from data_gen.scenes import get_scene

    scene = get_scene(name)
    if name == "cornell":
        rect = scene.lights[0]
        light = SpotLight(tuple(rect.centre), (0.0, -1.0, 0.0), cone_angle=CORNELL_CONE)
    else:
        light = scene.lights[0]
    return scene, light


def cpu_time(fn):
    c0 = time.process_time()
    out = fn()
    return out, time.process_time() - c0


def run_motion(renderer, scene, light, motion: str, frames: int, cfg: dict, pcs_settings: dict, log,
               sweep: bool = False, still: dict | None = None) -> dict:
    """One (scene, motion): per-frame errors and costs of every method.

    ``sweep``: only the paper's update ("ema"), no plain tests (the exponent sweep). ``still``: a
    dict that keeps the held camera's G-buffer and truth between runs (a still motion renders them
    once)."""
    from data_gen.reference import hard_shadow

    n, big = cfg["map"], 4 * cfg["map"]
    w, h = cfg["width"], cfg["height"]
    t0 = scene.time(0)
    with_big = motion != "occluder" and not sweep
    pcs_kinds = {f"pixel-correct {n}": PixelCorrectSettings(**{**PAPER, **pcs_settings})}
    if not sweep:
        pcs_kinds[f"pixel-correct weighted {n}"] = PixelCorrectSettings(**{**WEIGHTED, **pcs_settings})
        pcs_kinds[f"pixel-correct nearest {n}"] = PixelCorrectSettings(**{**pcs_settings, **NEAREST})
    plain = [] if sweep else [f"plain {n}", f"pcf3 {n}"] + ([f"plain {n} jittered"] if motion != "occluder" else [])
    methods = [*plain, *pcs_kinds] + ([f"plain {big}"] if with_big else [])
    rows = {m: dict(edge=[], hit=[], wrong_edge=[], recent=[]) for m in methods}
    costs = {m: [] for m in methods}
    taps_cost, flicker_prev, flicker = [], {}, {m: [] for m in methods}
    recent_pixels = []  # per frame: the pixels whose truth changed in the last 2 frames (0 where none)
    stream = FrameStream()
    techniques = {name: PixelCorrectShadows(st) for name, st in pcs_kinds.items()}
    pcs = techniques[f"pixel-correct {n}"]
    truths, last = [], {}
    still = {} if still is None else still
    for k in range(frames):
        cam_k = scene.camera(0 if motion != "orbit" else k, w, h)
        time_k = scene.time(k) if motion == "occluder" else t0
        if motion == "still" and still:
            gb, truth = still["gbuffer"], still["truth"]
        else:
            cam_p = scene.camera(0 if motion != "orbit" else k - 1, w, h)
            time_p = scene.time(k - 1) if motion == "occluder" else t0
            gb = renderer.render(cam_k, time_k, prev=(cam_p, time_p))
            truth = hard_shadow(renderer, gb, light, time_k)
            if motion == "still":
                still.update(gbuffer=gb, truth=truth)
        truths.append(truth)
        hit = gb.hit
        band = edge_band(truth, hit, EDGE_WIDTH)
        recent = None
        if motion == "occluder" and k >= 2:
            recent = hit & ((truths[-1] != truths[-2]) | (truths[-2] != truths[-3]))
            recent = recent if bool(recent.any()) else None
        recent_pixels.append(0 if recent is None else int(recent.sum()))
        time_prev = scene.time(k - 1) if motion == "occluder" else t0
        jit_map = renderer.shadow_map(light, time_k, n, jitter=map_jitter(k), moved_since=time_prev)
        outs = {}
        # held still, the unjittered maps' tests see the same inputs every frame: after STILL_REPEATS frames
        # (the cost medians) their outputs are those of the last run
        fixed = motion == "still" and k >= STILL_REPEATS
        if not sweep:
            # a moving scene needs a new map every frame: plain shadow mapping then tests the same (jittered)
            # render as pixel-correct, which costs one map render per frame instead of two
            plain_map = jit_map if motion == "occluder" else renderer.shadow_map(light, time_k, n)
            # timed every frame, beside pixel-correct's update: the cost ratio compares the same frames
            outs[f"plain {n}"], costs_plain = cpu_time(lambda: shadow_test(gb, plain_map).visibility)
            costs[f"plain {n}"].append(costs_plain)
        if not sweep and fixed:
            outs.update({m: last[m] for m in (f"pcf3 {n}", f"plain {big}")})
        elif not sweep:
            outs[f"pcf3 {n}"], c = cpu_time(lambda: shadow_test(gb, plain_map, pcf=3).visibility)
            costs[f"pcf3 {n}"].append(c)
            if with_big:
                big_map = renderer.shadow_map(light, time_k, big)
                outs[f"plain {big}"], c = cpu_time(lambda: shadow_test(gb, big_map).visibility)
                costs[f"plain {big}"].append(c)
            last = dict(outs)
        if not sweep and motion != "occluder":
            outs[f"plain {n} jittered"], c = cpu_time(lambda: shadow_test(gb, jit_map).visibility)
            costs[f"plain {n} jittered"].append(c)
        frame = stream.next(gb, cam_k, scene_static=motion != "occluder")
        if frame.previous is not None:
            _, c = cpu_time(lambda: frame.taps(pcs.settings.reproject))
            taps_cost.append(c)
        for name, tech in techniques.items():
            outs[name], c = cpu_time(lambda tech=tech: tech.update(frame, jit_map))
            costs[name].append(c)
        for m, f in outs.items():
            r = rows[m]
            r["edge"].append(float(mean_abs_error(f, truth, band)) if bool(band.any()) else math.nan)
            r["wrong_edge"].append(float(misclassified_fraction(f, truth, band)) if bool(band.any()) else math.nan)
            r["hit"].append(float(mean_abs_error(f, truth, hit)))
            r["recent"].append(float(mean_abs_error(f, truth, recent)) if recent is not None else math.nan)
            if motion == "still":
                if m in flicker_prev:
                    pair = torch.cat([flicker_prev[m], f])
                    flicker[m].append(float(temporal_flicker(pair, torch.cat([hit, hit]))))
                flicker_prev[m] = f
        if k % 10 == 0 or k == frames - 1:
            log(f"  {motion} frame {k}: edge " + ", ".join(f"{m} {rows[m]['edge'][-1]:.4f}" for m in methods))
    out = dict(methods=methods, frames=frames, errors=rows,
               test_cpu_s={m: statistics.median(v[1:] or v) for m, v in costs.items()},
               test_cpu_s_frames=costs, recent_pixels=recent_pixels,
               taps_cpu_s=statistics.median(taps_cost) if taps_cost else None,
               exponent_last=pcs.exponent.tolist())
    if motion == "still":
        out["flicker"] = {m: statistics.mean(v) if v else 0.0 for m, v in flicker.items()}
    return out


def map_render_times(renderer, light, sizes, t0) -> dict:
    """Wall seconds of one map render per size: the unjittered maps the plain methods then test (kept in
    the renderer's cache, so the motions render none of them again)."""
    out = {}
    for s in sizes:
        w0 = time.perf_counter()
        renderer.shadow_map(light, t0, s)
        out[str(s)] = time.perf_counter() - w0
    return out


def targets(scene_res: dict, n: int, kind: str = "pixel-correct") -> dict:
    """The issue's targets for one pixel-correct variant, measured (True / False with the numbers)."""
    res = {}
    big = 4 * n
    st = scene_res.get("still")
    if st:
        e = st["errors"]
        pc, pb = e[f"{kind} {n}"]["edge"], e[f"plain {big}"]["edge"][0]
        first = next((k for k, v in enumerate(pc) if v < pb), None)
        wc, wb = e[f"{kind} {n}"]["wrong_edge"], e[f"plain {big}"]["wrong_edge"][0]
        first_w = next((k for k, v in enumerate(wc) if v < wb), None)
        res["still_edge_below_plain_4x_by_frame_30"] = dict(ok=first is not None and first < 30, first_frame=first,
                                                           plain_4x=pb, pixel_correct_last=pc[-1])
        res["still_misclassified_below_plain_4x_by_frame_30"] = dict(
            ok=first_w is not None and first_w < 30, first_frame=first_w, plain_4x=wb, pixel_correct_last=wc[-1])
        c = st["test_cpu_s"]
        ratio = c[f"{kind} {n}"] / c[f"plain {n}"]
        # per frame (the first, which builds no history, left out): both timed on the same frame
        per = st.get("test_cpu_s_frames", {})
        frame_ratios = [a / b for a, b in zip(per.get(f"{kind} {n}", [])[1:], per.get(f"plain {n}", [])[1:]) if b > 0]
        res["cost_at_most_1_3x_plain_test"] = dict(ok=ratio <= 1.3, ratio=ratio,
                                                  median_of_frame_ratios=statistics.median(frame_ratios)
                                                  if frame_ratios else math.nan,
                                                  ratio_with_taps=(c[f"{kind} {n}"] + (st["taps_cpu_s"] or 0.0))
                                                  / c[f"plain {n}"])
    ob = scene_res.get("orbit")
    if ob:
        pc, pl = ob["errors"][f"{kind} {n}"]["edge"], ob["errors"][f"plain {n}"]["edge"]
        ratios = [a / b for a, b in zip(pc, pl) if b > 0 and math.isfinite(a) and math.isfinite(b)]
        worst = max(ratios, default=math.nan)
        jit = ob["errors"].get(f"plain {n} jittered", {}).get("edge", [])
        noise = max((a / b for a, b in zip(jit, pl) if b > 0), default=math.nan)
        res["orbit_edge_never_5pct_worse"] = dict(ok=worst <= 1.05, worst_ratio=worst,
                                                  worst_frame=ratios.index(worst) if ratios else None,
                                                  median_ratio=statistics.median(ratios) if ratios else math.nan,
                                                  jittered_plain_worst_ratio=noise)
    oc = scene_res.get("occluder")
    if oc:
        pc, pl = oc["errors"][f"{kind} {n}"]["recent"], oc["errors"][f"plain {n}"]["recent"]
        npx = oc.get("recent_pixels", [1] * len(pc))
        pairs = [(a, b, c) for a, b, c in zip(pc, pl, npx) if math.isfinite(a) and math.isfinite(b)]
        mean_pc = statistics.mean(a for a, _, _ in pairs) if pairs else math.nan
        mean_pl = statistics.mean(b for _, b, _ in pairs) if pairs else math.nan
        # the same errors pooled over every (pixel, frame) of the changed set: each pixel weighs the same
        total = sum(c for _, _, c in pairs)
        pooled_pc = sum(a * c for a, _, c in pairs) / total if total else math.nan
        pooled_pl = sum(b * c for _, b, c in pairs) / total if total else math.nan
        res["occluder_recent_error_not_above_plain"] = dict(ok=mean_pc <= mean_pl, pixel_correct=mean_pc, plain=mean_pl,
                                                            frames_measured=len(pairs), pooled_pixel_correct=pooled_pc,
                                                            pooled_plain=pooled_pl, pixel_frames=total)
    return res


def run_scene(args, name: str, si: int) -> dict:
    """One scene: its three motions, its targets (and on the first scene the exponent sweep)."""
    from data_gen.raycast import Renderer

    torch.set_num_threads(1)
    cfg = dict(width=args.width, height=args.height, map=args.map)

    def log(msg):
        print(f"[{name}] {msg}", flush=True)

    scene, light = scene_and_light(name)
    renderer = Renderer(scene, threads=2)
    renderer.shadow_map_cache_bytes = CACHE_BYTES
    log(type(light).__name__)
    w_scene = time.perf_counter()
    sres = dict(light=type(light).__name__, map_render_s=map_render_times(renderer, light, (args.map, 4 * args.map),
                                                                         scene.time(0)))
    held = {}
    for motion in ("still", "orbit", "occluder"):
        frames = args.occluder_frames if motion == "occluder" else args.frames
        w0 = time.perf_counter()
        sres[motion] = run_motion(renderer, scene, light, motion, frames, cfg, {}, log, still=held)
        sres[motion]["wall_s"] = time.perf_counter() - w0
    if si == 0:
        sweep = {}
        for m in M_SWEEP:
            r = run_motion(renderer, scene, light, "still", min(args.frames, SWEEP_FRAMES), cfg,
                           dict(exponent_still=m), lambda _: None, sweep=True, still=held)
            sweep[f"ema m={m:g}"] = r["errors"][f"pixel-correct {args.map}"]
        sres["exponent_sweep_still"] = sweep
    sres["targets"] = {kind: targets(sres, args.map, kind) for kind in KINDS}
    sres["map_renders"] = renderer.shadow_map_renders
    sres["wall_s"] = time.perf_counter() - w_scene
    for kind, tg in sres["targets"].items():
        log(f"{kind} targets: " + "; ".join(f"{k} {v['ok']}" for k, v in tg.items()))
    return sres


def run(args) -> dict:
    torch.set_num_threads(1)
    cfg = dict(width=args.width, height=args.height, map=args.map, frames=args.frames,
               occluder_frames=args.occluder_frames, scenes=args.scenes)
    result = dict(config=cfg, quick=args.quick, cpu=cpu_facts(), torch_threads=1, scenes={})

    default = PixelCorrectSettings()
    if args.jobs > 1 and len(args.scenes) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(args.jobs, len(args.scenes))) as pool:
            parts = list(pool.map(run_scene, [args] * len(args.scenes), args.scenes, range(len(args.scenes))))
    else:
        parts = [run_scene(args, name, si) for si, name in enumerate(args.scenes)]
    for name, sres in zip(args.scenes, parts):
        result["scenes"][name] = sres
    result["default_settings"] = dict(update=default.update, exponent_still=default.exponent_still,
                                      exponent_moving=default.exponent_moving, fast_motion=default.fast_motion)
    return result


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(result["scenes"])
    motions = ("still", "orbit", "occluder")
    fig, axes = plt.subplots(len(scenes), 4, figsize=(18, 3.6 * len(scenes)), squeeze=False)
    for i, name in enumerate(scenes):
        sres = result["scenes"][name]
        for j, motion in enumerate(motions):
            ax = axes[i][j]
            r = sres[motion]
            key = "recent" if motion == "occluder" else "edge"
            for m in r["methods"]:
                ax.plot(r["errors"][m][key], label=m)
            ax.set_title(f"{name} / {motion}: {'changed-pixel' if key == 'recent' else 'edge-band'} mean |f - truth|",
                         fontsize=9)
            ax.set_xlabel("frame")
            ax.set_yscale("log")
            if j == 0:
                ax.legend(fontsize=7)
        ax = axes[i][3]
        st = sres["still"]
        for m in st["methods"]:
            ax.scatter([st["test_cpu_s"][m] * 1e3], [st["errors"][m]["edge"][-1]], label=m)
        ax.set_xlabel("per-frame test (+ history) CPU ms, 1 thread")
        ax.set_ylabel("still: last-frame edge error")
        ax.set_title(f"{name}: error against time", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="orbit only, 160x90, 12 frames, maps 256 / 1024")
    p.add_argument("--scenes", nargs="+", default=["orbit", "cornell", "sculpture"])
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--map", type=int, default=1024, help="N: the base map size (plain 4N is the comparison)")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--occluder-frames", type=int, default=16)
    p.add_argument("--jobs", type=int, default=1, help="scenes run in this many processes at once")
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.width, args.height, args.map, args.frames, args.occluder_frames = \
            ["orbit"], 160, 90, 256, 12, 8
    result = run(args)
    name = "shadows_quick" if args.quick else "shadows"
    out = write_result(name, result)
    plot(result, figure_path(name))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
