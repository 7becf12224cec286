"""FramePipeline: every skip on against every skip off, in the same run, on the ``static``, ``orbit`` and
``sculpture`` scenes with TemporalSSAO, pixel-correct shadows of the scene's sun and the reprojection
cache of an expensive shader.

Run:  .venv/bin/python -m benchmarks.pipeline [--quick]

Per scene the G-buffers and the sun's shadow maps (Embree, data_gen; 1024^2, jittered by
``map_jitter(frame)``, rendered outside the timed frame: the same maps for every mode) are made once;
then the same frames go through two pipelines, ``{"ao": TemporalSSAO, "shadows": PixelCorrectShadows}``
plus a cache of the shader below:

* ``on``: PipelineSettings() (static frames, camera-only motion, converged pixels with the refresh);
* ``off``: every skip off (TSSAO's invalidation over the whole image, every pixel shaded).

The shader is 8-octave fBm texture times a Lambert term, plus a small per-frame dither
(``DITHER``, so that the standard error is a real estimate), run only on the shade mask's pixels
(``FramePipeline.shade``). The cache accumulates with alpha 0.1 and a history cap of ``CAP`` frames
(a converged pixel is one at the cap with a standard error below the default threshold).

Reported per scene and mode: the median wall time per frame (whole frame: decide, shade, the cache,
TSSAO; over all frames but the first, and from frame ``2 * CAP`` on, when still pixels have converged)
and per step, the shaded pixels per frame (both spans; the targets use the later one), the
reprojection tap sets per frame, and the PSNR of the cache's output against the noise-free shader
run on every pixel (frames past the first ``CAP``), so ``on`` and ``off`` are compared on the same
frames. Targets of issue 18 (checked and reported, not asserted): ``static`` per-frame cost with
skips <= 0.1x of ``orbit``'s; ``orbit`` >= 1.5x fewer shaded pixels with skips at a PSNR difference
< 0.1 dB.

Two more rows per run:

* ``static_deterministic``: ``static`` again without the shader's dither, on against off. The skips
  keep a converged pixel's history instead of averaging in new samples; with a noisy shader the two
  outputs differ by that noise (the dithered row's ``max_abs_diff_on_off_steady``, against the
  estimator's own standard error), with a deterministic one they must agree to float32 rounding.
* ``shared_taps`` (``orbit``, every skip off so both sides do the same work): the three techniques in
  one pipeline (one set of reprojection taps per frame) against each in a pipeline of its own (three
  sets: the cache alone computes its taps inside its compiled step), CPU time of ``begin`` + ``finish``
  per frame (the shader and the map renders excluded: the same for both), and the time of one
  reprojection (``reprojection_taps`` of the frame pair with the default settings). Target: the
  separate runs cost at least two reprojections more.

On ``orbit`` a sweep of the convergence test (the cache alone; TSSAO does not change the shade mask):
the bound at 0.5 / 0.75 / 1.5 / 2 x its default and the ``"change"`` test, and the default test at 0.75 /
1 x without the blur test (``converged_blur=False``): shaded pixels against PSNR.

``--supersample``: the issue's pipeline, TSSAO + amortized supersampling + shadows + the cache. The frames
are rendered with the supersampler's jitter schedule (``subpixel_jitter(frame, 1)``, what its
``next_jitter()`` asks for), the supersampler takes the samples (``SAMPLE``, ``FRESH``: the shader's samples
where the shade mask shaded, the cache's mean at converged pixels, which its buffers do not count as new
samples) and computes its own taps (recorded as ``own_tap_sets``). The cache accumulates the jittered
samples of its pixel (the jitter-free motion convention of TAA: its history is the pixel's mean, the cache's
PSNR is against the noise-free shader at this frame's jittered positions). Per mode also the supersampler's
PSNR against the noise-free shader averaged at the four quadrant centres of each pixel (a 2x2 supersampled
reference, every fourth frame from ``CAP`` on) and the largest on/off difference of its output; no sweep or
shared-taps rows (its taps are its own, computed from its jitter-shifted motion, which no other technique uses).

Writes benchmarks/results/pipeline.json and pipeline.png (``--quick``: pipeline_quick.*, 192x108, 24
frames; ``--no-shadows``: ``*_no_shadows.*``, the pipeline of cache + TSSAO alone; ``--supersample``:
``*_supersample.*``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.reproject import ReprojectSettings, reprojection_taps
from tctorch.pipeline import FRESH, SAMPLE, FramePipeline
from tctorch.techniques.shadows import PixelCorrectShadows, map_jitter
from tctorch.techniques.supersample import SUBPIXEL_OFFSETS, AmortizedSupersampler, subpixel_jitter
from tctorch.techniques.tssao import DEFAULT_FILTER_SAMPLES, TemporalSSAO
from tctorch.utils.metrics import psnr
from tctorch.utils.shading import fbm

SCENES = ("static", "orbit", "sculpture")
MAP_SIZE = 1024  # texels: the sun's shadow map
FULL = dict(width=640, height=360, frames=60)
QUICK = dict(width=192, height=108, frames=24)
CAP = 8.0  # frames: the cache's history cap (a pixel at the cap may count as converged)
AO_SAMPLES = 8  # TSSAO's k
AO_MAX_SAMPLES = DEFAULT_FILTER_SAMPLES  # TSSAO's cap n_max (128, 16 frames, the default 500 would take 63):
#                                          at the cap its filter is off, so a static frame draws no sample
DITHER = 0.002  # sample units: per-frame noise of the shader (a standard error to estimate)
OCTAVES = 8
LIGHT = torch.tensor([0.3, -0.8, -0.5])


def shade_rows(rows: dict, frame_index: int, dither: float = DITHER) -> torch.Tensor:
    """``(N, 3)`` the shader on ``(N, C)`` rows of position and normal (noise-free for ``frame_index < 0``
    or ``dither = 0``)."""
    p, n = rows["position"].float(), rows["normal"].float()
    tex = fbm(p, octaves=OCTAVES, frequency=2.0)
    light = LIGHT / LIGHT.norm()
    diffuse = (n * light).sum(-1, keepdim=True).clamp_min(0.0)
    base = (0.2 + 0.8 * diffuse) * tex * torch.tensor([0.9, 0.7, 0.5])
    if frame_index < 0 or dither == 0:
        return base
    g = torch.Generator().manual_seed(frame_index)
    return base + dither * torch.randn(base.shape, generator=g)


def render(scene_name: str, cfg: dict, jittered: bool = False):
    """``(frames, renderer, scene)``: per frame ``(G-buffer, camera, shadow map)``; ``jittered``: rendered
    with the supersampler's jitter schedule (``subpixel_jitter(frame, 1)``)."""
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene(scene_name)
    renderer = Renderer(scene, threads=2)
    sun = scene.lights[0]
    frames = []
    for f in range(cfg["frames"]):
        jitter = subpixel_jitter(f, SS_QUADRANT_JITTER) if jittered else (0.0, 0.0)
        cam = scene.camera(f, cfg["width"], cfg["height"], jitter)
        t, t_prev = scene.time(f), scene.time(max(f - 1, 0))
        prev = scene.camera(max(f - 1, 0), cfg["width"], cfg["height"])
        smap = renderer.shadow_map(sun, t, cfg.get("map_size", MAP_SIZE), jitter=map_jitter(f), moved_since=t_prev)
        frames.append((renderer.render(cam, t, prev=(prev, t_prev)), cam, smap))
    return frames, renderer, scene


def supersampled_reference(renderer, scene, f: int, cfg: dict) -> torch.Tensor:
    """``(1, 3, H, W)`` the noise-free shader averaged over the four quadrant centres of each pixel
    (``SUBPIXEL_OFFSETS``, rendered with those jitters; 0 at background samples)."""
    prev = scene.camera(max(f - 1, 0), cfg["width"], cfg["height"])
    t, t_prev = scene.time(f), scene.time(max(f - 1, 0))
    return sum(full_image(renderer.render(scene.camera(f, cfg["width"], cfg["height"], off), t, prev=(prev, t_prev)))
               for off in SUBPIXEL_OFFSETS) / len(SUBPIXEL_OFFSETS)


def full_image(gb) -> torch.Tensor:
    """``(B, 3, H, W)`` the noise-free shader at every pixel (0 at background)."""
    b, h, w = gb.shape
    rows = {k: getattr(gb, k).permute(0, 2, 3, 1).reshape(-1, getattr(gb, k).shape[1]) for k in ("position", "normal")}
    img = shade_rows(rows, -1).reshape(b, h, w, 3).permute(0, 3, 1, 2)
    return torch.where(gb.hit, img, 0.0)


THRESHOLD = 0.5 / 255.0  # the pipeline's default convergence bound (DEFAULT_CONVERGED_ERROR)
SWEEP = (("error", 0.5), ("error", 0.75), ("error", 1.5), ("error", 2.0), ("change", 0.5), ("change", 0.75),
         ("change", 1.0))  # (converged_test, bound / THRESHOLD); ("error", 1) is the default, the "on" row
NO_BLUR_SWEEP = (0.75, 1.0)  # bound / THRESHOLD of the rows without the blur test (converged_blur=False)
SS_QUADRANT_JITTER = 1.0  # the supersampler's default in-quadrant jitter (SupersampleSettings.quadrant_jitter)
SS_REFERENCE_EVERY = 4  # frames between the supersampler's 2x2 reference renders
SHARED_REPEATS = 3  # passes over the sequence in the shared-taps row (its saving is a few % of a frame)
OFF = dict(static=False, camera_only=False, converged=False)


def make_cache() -> ReprojectionCache:
    return ReprojectionCache(accumulate=AccumulateSettings(alpha=0.1, max_length=CAP))


def make_techniques(ao: bool = True, shadows: bool = True, supersample: bool = False) -> dict:
    techniques = {"ao": TemporalSSAO(samples=AO_SAMPLES, max_samples=AO_MAX_SAMPLES)} if ao else {}
    if shadows:
        techniques["shadows"] = PixelCorrectShadows()
    if supersample:
        techniques["supersample"] = AmortizedSupersampler(quadrant_jitter=SS_QUADRANT_JITTER)
    return techniques


def make_pipe(ao: bool, shadows: bool = True, supersample: bool = False, **kw) -> FramePipeline:
    return FramePipeline(make_techniques(ao, shadows, supersample), cache=make_cache(), **kw)


def run(frames, modes: dict[str, dict], ao: bool = True, shadows: bool = True, dither: float = DITHER,
        shadow_truth: torch.Tensor | None = None, supersample_truth: dict | None = None) -> dict:
    """The frames through one pipeline per mode (``{name: PipelineSettings overrides}``), in lockstep;
    per mode the figures of the module notes, and the largest on/off output differences; with
    ``shadow_truth`` ``(1, 1, H, W)`` (the last frame's ray-traced visibility), the mean
    ``|shadows - truth|`` over its hit pixels per mode; with ``supersample_truth`` (``{frame: (1, 3, H, W)}``,
    :func:`supersampled_reference`) the pipeline includes the supersampler (on the cache's output) and
    its mean PSNR over those frames is reported per mode."""
    supersample = supersample_truth is not None
    pipes = {m: make_pipe(ao, shadows, supersample, **kw) for m, kw in modes.items()}
    stats = {m: dict(wall=[], cpu=[], shade_cpu=[], shaded=[], taps=[], quality=[], ss_quality=[], own_taps=[])
             for m in modes}
    diff = {"cache": 0.0} | ({"ao": 0.0} if ao else {}) | ({"shadows": 0.0} if shadows else {}) \
        | ({"supersample": 0.0} if supersample else {})
    steady = int(2 * CAP)  # frames from which every still pixel has had time to converge
    for f, (gb, cam, smap) in enumerate(frames):
        outs = {}
        for m, pipe in pipes.items():
            st = stats[m]
            c0, t0 = time.process_time(), time.perf_counter()
            pipe.begin(gb, cam)
            out = torch.zeros(1, 3, *gb.shape[1:])
            c1 = time.process_time()
            pipe.shade(lambda rows, pix, f=f: shade_rows(rows, f, dither), out, layers=("position", "normal"))
            st["shade_cpu"].append(time.process_time() - c1)
            inputs = ({"shadows": (smap,)} if shadows else {}) \
                | ({"supersample": (SAMPLE, FRESH)} if supersample else {})
            res = pipe.finish(out, inputs or None)
            st["wall"].append(time.perf_counter() - t0)
            st["cpu"].append(time.process_time() - c0)
            st["shaded"].append(pipe.record.shaded)
            st["taps"].append(pipe.record.tap_sets)
            st["own_taps"].append(sum(pipe.record.own_tap_sets.values()))
            if f >= CAP:
                st["quality"].append(float(psnr(torch.where(gb.hit, res["cache"], 0.0), full_image(gb))))
            if supersample and f in supersample_truth:
                st["ss_quality"].append(float(psnr(res["supersample"], supersample_truth[f])))
            outs[m] = res
        if f >= steady and "on" in outs and "off" in outs:
            for k in outs["on"]:
                diff[k] = max(diff[k], float((outs["on"][k] - outs["off"][k]).abs().max()))
    result = {}
    if shadow_truth is not None and shadows:
        hit = frames[-1][0].hit
        result["shadow_error_last_frame"] = {m: float((outs[m]["shadows"] - shadow_truth).abs()[hit].mean())
                                             for m in modes}
    for m, pipe in pipes.items():
        st, recs = stats[m], pipe.records[1:]
        steps = {k: statistics.median(r.seconds[k] for r in recs) for k in recs[0].seconds}
        result[m] = dict(
            frame_s=statistics.median(st["wall"][1:]), frame_steady_s=statistics.median(st["wall"][steady:]),
            cpu_steady_s=statistics.median(st["cpu"][steady:]),
            shade_cpu_steady_s=statistics.median(st["shade_cpu"][steady:]), steps_s=steps,
            shaded_mean=statistics.mean(st["shaded"][1:]), shaded_steady=statistics.mean(st["shaded"][steady:]),
            pixels=recs[0].pixels, background_mean=statistics.mean(r.background for r in recs),
            tap_sets=sorted(set(st["taps"][1:])), own_tap_sets=sorted(set(st["own_taps"][1:])),
            psnr_db=statistics.mean(st["quality"]),
            ao_reused_steady=statistics.mean(r.reused.get("ao", 0) for r in recs[steady - 1:]),
            scene_static=sorted({str(r.scene_static) for r in recs}),
            skipped=sorted({k for r in recs for k in r.skipped}))
        if supersample:
            result[m]["supersample_psnr_db"] = statistics.mean(st["ss_quality"])
    if "on" in modes and "off" in modes:
        result["max_abs_diff_on_off_steady"] = diff
        # the scale of the noise the skips keep: the cache's own standard error at the steady frames
        se = pipes["on"].cache.standard_error().amax(1, keepdim=True)
        result["cache_standard_error_median_last_frame"] = float(se[frames[-1][0].hit].median())
    return result


def shared_taps(frames, repeats: int = SHARED_REPEATS) -> dict:
    """One pipeline of cache + TSSAO + pixel-correct shadows against each in a pipeline of its own,
    every skip off; CPU seconds per frame of ``begin`` + ``finish`` (module notes), and of one
    ``reprojection_taps`` call, over ``repeats`` passes of the sequence (fresh techniques each pass;
    the two sides alternate which runs first): medians over the frames after each pass's first."""
    t_together, t_alone, t_taps, tap_sets = [], [], [], dict(together=set(), alone=set())
    samples = [full_image(gb) for gb, _, _ in frames]  # any sample (0 at background): the same for both sides
    for rep in range(repeats):
        together = FramePipeline(make_techniques(), cache=make_cache(), **OFF)
        tech = make_techniques()
        alone = {"cache": FramePipeline(None, cache=make_cache(), **OFF),
                 "ao": FramePipeline({"ao": tech["ao"]}, **OFF),
                 "shadows": FramePipeline({"shadows": tech["shadows"]}, **OFF)}
        prev = None
        for f, ((gb, cam, smap), out) in enumerate(zip(frames, samples, strict=True)):

            def run_together():
                c0 = time.process_time()
                together.begin(gb, cam)
                together.finish(out, {"shadows": (smap,)})
                return time.process_time() - c0, together.record.tap_sets

            def run_alone():
                c0, sets = time.process_time(), 0
                for name, pipe in alone.items():
                    pipe.begin(gb, cam)
                    if name == "cache":
                        pipe.finish(out)
                    else:
                        pipe.finish(None, {"shadows": (smap,)} if name == "shadows" else None)
                    sets += pipe.record.tap_sets
                return time.process_time() - c0, sets

            order = (run_together, run_alone) if (f + rep) % 2 == 0 else (run_alone, run_together)
            res = {fn: fn() for fn in order}
            if prev is not None:
                (tt, st), (ta, sa) = res[run_together], res[run_alone]
                t_together.append(tt), t_alone.append(ta)
                tap_sets["together"].add(st), tap_sets["alone"].add(sa)
                c0 = time.process_time()
                reprojection_taps(gb, prev[0], ReprojectSettings(), cam, prev[1])
                t_taps.append(time.process_time() - c0)
            prev = (gb, cam)
    tog, alo, taps = (statistics.median(x) for x in (t_together, t_alone, t_taps))
    saved = sorted(a - t for a, t in zip(t_alone, t_together, strict=True))
    q = len(saved) // 4
    return dict(repeats=repeats, frames_timed=len(saved), together_cpu_s=tog, separate_cpu_s=alo,
                one_reprojection_cpu_s=taps, saved_cpu_s=alo - tog,
                saved_per_frame_median_cpu_s=statistics.median(saved),
                saved_per_frame_quartiles_cpu_s=[saved[q], saved[-q - 1]],
                saved_in_reprojections=(alo - tog) / taps,
                saved_in_reprojections_median_of_frames=statistics.median(saved) / taps,
                tap_sets_together=sorted(tap_sets["together"]), tap_sets_separate=sorted(tap_sets["alone"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="192x108, 24 frames")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default torch's; 1 on a machine shared with other jobs)")
    ap.add_argument("--no-shadows", action="store_true",
                    help="the pipeline without pixel-correct shadows (cache + TSSAO; no shared-taps row)")
    ap.add_argument("--supersample", action="store_true",
                    help="the issue's pipeline: amortized supersampling too, jittered frames (module notes)")
    ap.add_argument("--scenes", default=",".join(SCENES),
                    help="comma-separated subset of the scenes (default all; the targets need static and orbit, "
                         "a subset writes *_<scenes>.json)")
    args = ap.parse_args(argv)
    scenes = tuple(s for s in args.scenes.split(",") if s)
    unknown = [s for s in scenes if s not in SCENES]
    if unknown or not scenes:
        ap.error(f"--scenes: expected a comma-separated subset of {', '.join(SCENES)}, got {args.scenes!r}")
    shadows, ss = not args.no_shadows, args.supersample
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = QUICK if args.quick else FULL
    torch.manual_seed(0)
    result = {"command": "python -m benchmarks.pipeline" + (" --quick" if args.quick else "")
              + (f" --threads {args.threads}" if args.threads is not None else "")
              + (" --no-shadows" if args.no_shadows else "") + (" --supersample" if ss else "")
              + (f" --scenes {','.join(scenes)}" if scenes != SCENES else ""), "config": cfg,
              "techniques": ["cache", "ao"] + (["shadows"] if shadows else []) + (["supersample"] if ss else []),
              "machine": machine_info(), "scenes": {}}
    for name in scenes:
        frames, renderer, scene = render(name, cfg, jittered=ss)
        ss_truth = {f: supersampled_reference(renderer, scene, f, cfg)
                    for f in range(int(CAP), len(frames), SS_REFERENCE_EVERY)} if ss else None
        truth = None
        if name == "static" and shadows:
            from data_gen.reference import hard_shadow
            truth = hard_shadow(renderer, frames[-1][0], scene.lights[0], scene.time(len(frames) - 1))
        r = run(frames, {"on": {}, "off": OFF}, shadows=shadows, shadow_truth=truth, supersample_truth=ss_truth)
        on, off = r["on"], r["off"]
        result["scenes"][name] = {
            "on": on, "off": off, "max_abs_diff_on_off_steady": r["max_abs_diff_on_off_steady"],
            "cache_standard_error_median_last_frame": r["cache_standard_error_median_last_frame"],
            "shaded_ratio_off_over_on": off["shaded_mean"] / max(on["shaded_mean"], 1.0),
            "steady_shaded_ratio_off_over_on": off["shaded_steady"] / max(on["shaded_steady"], 1.0),
            "psnr_on_minus_off_db": on["psnr_db"] - off["psnr_db"],
            "time_ratio_on_over_off": on["frame_s"] / off["frame_s"]}
        if ss:
            result["scenes"][name]["supersample_psnr_on_minus_off_db"] = \
                on["supersample_psnr_db"] - off["supersample_psnr_db"]
        for mode, x in (("on", on), ("off", off)):
            print(f"{name:9s} skips {mode:3s}: {x['frame_s'] * 1e3:8.1f} ms/frame ({x['frame_steady_s'] * 1e3:.1f} "
                  f"wall, {x['cpu_steady_s'] * 1e3:.1f} cpu from frame {int(2 * CAP)}), shaded {x['shaded_mean']:9.0f} "
                  f"({x['shaded_steady']:.0f}) of {x['pixels']} px ({x['background_mean']:.0f} background), "
                  f"PSNR {x['psnr_db']:.2f} dB" + (f" (supersampler {x['supersample_psnr_db']:.2f} dB)" if ss else "")
                  + f", tap sets {x['tap_sets']} (own {x['own_tap_sets']}), AO reused {x['ao_reused_steady']:.0f} px, "
                  f"steps {', '.join(f'{k} {v * 1e3:.1f} ms' for k, v in x['steps_s'].items())}")
        print(f"{name:9s} max |on - off| from frame {int(2 * CAP)}: {r['max_abs_diff_on_off_steady']} "
              f"(the cache's median standard error {r['cache_standard_error_median_last_frame']:.2g})")
        if "shadow_error_last_frame" in r:
            result["scenes"][name]["shadow_error_last_frame"] = r["shadow_error_last_frame"]
            print(f"{name:9s} shadows, mean |f - truth| at the last frame: {r['shadow_error_last_frame']}")
        if name == "static":
            det = run(frames, {"on": {}, "off": OFF}, shadows=shadows, dither=0.0, shadow_truth=truth,
                      supersample_truth=ss_truth)
            result["scenes"]["static_deterministic"] = dict(
                max_abs_diff_on_off_steady=det["max_abs_diff_on_off_steady"],
                shaded_steady_on=det["on"]["shaded_steady"], shaded_steady_off=det["off"]["shaded_steady"],
                cpu_steady_s_on=det["on"]["cpu_steady_s"], cpu_steady_s_off=det["off"]["cpu_steady_s"])
            print(f"static, no dither: max |on - off| from frame {int(2 * CAP)}: {det['max_abs_diff_on_off_steady']}")
        if name == "orbit" and shadows and not ss:
            sh = shared_taps(frames)
            result["shared_taps"] = sh
            print(f"shared taps (orbit, skips off, CPU per frame): one pipeline {sh['together_cpu_s'] * 1e3:.1f} ms "
                  f"(tap sets {sh['tap_sets_together']}), separately {sh['separate_cpu_s'] * 1e3:.1f} ms (tap sets "
                  f"{sh['tap_sets_separate']}); one reprojection {sh['one_reprojection_cpu_s'] * 1e3:.1f} ms; saved "
                  f"{sh['saved_in_reprojections']:.2f} reprojections")
            # the convergence test's trade-off: shaded pixels against PSNR (the cache alone: TSSAO does
            # not change the shade mask)
            modes = {"off": OFF} | {f"{t} {k:g}": dict(converged_test=t, converged_error=k * THRESHOLD)
                                   for t, k in SWEEP} \
                | {f"error {k:g}, no blur test": dict(converged_blur=False, converged_error=k * THRESHOLD)
                   for k in NO_BLUR_SWEEP}
            sw = run(frames, modes, ao=False, shadows=False)
            result["scenes"][name]["sweep"] = {
                m: dict(shaded_steady=x["shaded_steady"], psnr_db=x["psnr_db"],
                        shaded_ratio_off_over_on=sw["off"]["shaded_steady"] / max(x["shaded_steady"], 1.0),
                        psnr_minus_off_db=x["psnr_db"] - sw["off"]["psnr_db"])
                for m, x in sw.items() if m != "off"}
            for m, x in result["scenes"][name]["sweep"].items():
                print(f"orbit sweep {m:10s}: shaded off/on {x['shaded_ratio_off_over_on']:.2f}x, "
                      f"PSNR on - off {x['psnr_minus_off_db']:+.3f} dB")
    name = ("pipeline_quick" if args.quick else "pipeline") + ("_no_shadows" if args.no_shadows else "") \
        + ("_supersample" if ss else "") + (f"_{'_'.join(scenes)}" if scenes != SCENES else "")
    if not {"static", "orbit"} <= set(scenes):
        print(f"wrote {write_result(name, result)} (no targets: they need static and orbit)")
        plot(result, figure_path(name))
        return 0
    s, o = result["scenes"]["static"], result["scenes"]["orbit"]
    targets = {
        "static cost with skips <= 0.1 x orbit's": s["on"]["frame_steady_s"] / o["on"]["frame_steady_s"],
        "static cost with skips <= 0.1 x orbit's (CPU time)": s["on"]["cpu_steady_s"] / o["on"]["cpu_steady_s"],
        "orbit shaded pixels off / on >= 1.5": o["steady_shaded_ratio_off_over_on"],
        "orbit |PSNR on - off| < 0.1 dB": abs(o["psnr_on_minus_off_db"]),
        "static, deterministic shader: max |on - off| of the cache within float32 rounding (< 1e-6)":
            result["scenes"]["static_deterministic"]["max_abs_diff_on_off_steady"]["cache"],
    }
    if ss:  # jittered samples differ from frame to frame: a kept history is not a new sample's equal
        del targets["static, deterministic shader: max |on - off| of the cache within float32 rounding (< 1e-6)"]
        result["static_deterministic_jittered_max_abs_diff_cache"] = \
            result["scenes"]["static_deterministic"]["max_abs_diff_on_off_steady"]["cache"]
        targets["orbit |supersampler PSNR on - off| < 0.1 dB"] = abs(o["supersample_psnr_on_minus_off_db"])
    if shadows and not ss:
        targets["shared taps: separate runs cost >= 2 reprojections more"] = min(
            result["shared_taps"]["saved_in_reprojections"],
            result["shared_taps"]["saved_in_reprojections_median_of_frames"])
    passed = {"static cost with skips <= 0.1 x orbit's": lambda v: v <= 0.1,
              "static cost with skips <= 0.1 x orbit's (CPU time)": lambda v: v <= 0.1,
              "orbit shaded pixels off / on >= 1.5": lambda v: v >= 1.5,
              "orbit |PSNR on - off| < 0.1 dB": lambda v: v < 0.1,
              "orbit |supersampler PSNR on - off| < 0.1 dB": lambda v: v < 0.1,
              "static, deterministic shader: max |on - off| of the cache within float32 rounding (< 1e-6)":
                  lambda v: v < 1e-6,
              "shared taps: separate runs cost >= 2 reprojections more": lambda v: v >= 2.0}
    result["targets"] = {k: dict(value=v, passed=passed[k](v)) for k, v in targets.items()}
    # what the static frame's cost is made of: the shader's call on the refreshed pixels (its fixed
    # per-call cost: ~100 torch ops per octave) against the rest of the frame
    result["static_on_cpu_split_s"] = dict(frame=s["on"]["cpu_steady_s"], shader_call=s["on"]["shade_cpu_steady_s"],
                                           rest=s["on"]["cpu_steady_s"] - s["on"]["shade_cpu_steady_s"],
                                           orbit_frame=o["on"]["cpu_steady_s"])
    print("static (skips on) CPU per frame: {frame:.4f} s, of which the shader's call on the refreshed pixels "
          "{shader_call:.4f} s, the rest {rest:.4f} s; orbit {orbit_frame:.4f} s"
          .format(**result["static_on_cpu_split_s"]))
    for k, v in result["targets"].items():
        print(f"{'PASS' if v['passed'] else 'FAIL'}  {k}: {v['value']:.3g}")
    print(f"wrote {write_result(name, result)}")
    plot(result, figure_path(name))
    return 0


def plot(result: dict, path) -> None:
    """CPU time per frame by scene and mode; the convergence test's shaded pixels against PSNR (orbit)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    a = ax[0]
    names = [n for n in result["scenes"] if "on" in result["scenes"][n]]
    for k, mode in enumerate(("on", "off")):
        a.bar([i + 0.4 * k for i in range(len(names))],
              [result["scenes"][n][mode]["cpu_steady_s"] * 1e3 for n in names], 0.4, label=f"skips {mode}")
    split = result.get("static_on_cpu_split_s")
    if split:
        a.bar([0], [split["shader_call"] * 1e3], 0.4, color="none", hatch="//", edgecolor="k",
              label="of it: the shader's call on the refreshed pixels")
    a.set_xticks([i + 0.2 for i in range(len(names))], names)
    a.set_ylabel("CPU ms / frame (steady)"), a.set_title("per-frame cost"), a.legend(fontsize=8)
    a = ax[1]
    sweep = result["scenes"].get("orbit", {}).get("sweep", {})
    for m, x in sweep.items():
        a.scatter(x["shaded_ratio_off_over_on"], x["psnr_minus_off_db"])
        a.annotate(m, (x["shaded_ratio_off_over_on"], x["psnr_minus_off_db"]), fontsize=8)
    a.axvline(1.5, ls=":", color="k"), a.axhline(-0.1, ls=":", color="k")
    a.set_xlabel("shaded pixels, skips off / on"), a.set_ylabel("PSNR on - off (dB)")
    a.set_title("orbit: convergence test (targets dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
