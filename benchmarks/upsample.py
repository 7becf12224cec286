"""Spatio-temporal upsampling on ``orbit`` and ``sculpture``: resize filters, joint-bilateral, temporal, both.

    .venv/bin/python -m benchmarks.upsample            # DEFAULT_RUNS, factors 2 and 4 (~25 min on 2 shared cores)
    .venv/bin/python -m benchmarks.upsample --quick    # orbit 192x108, 18 frames, a shorter 1080p timing (~1-2 min)
    .venv/bin/python -m benchmarks.upsample --jbu-only # rerun only the 1080p filter timing (a quieter moment)
    .venv/bin/python -m benchmarks.upsample --dataset-only   # rerun only the dataset-shading runs
    .venv/bin/python -m benchmarks.upsample --runs orbit:640x360:24:60   # scene:size:fbm frames:smooth frames,...

Writes ``benchmarks/results/upsample[_quick].json`` and ``.png`` (PSNR against time per frame).

The default runs (``DEFAULT_RUNS``, sized to ~25 min on two shared cores; the full-resolution fbm
reference is what costs): ``orbit`` (moving camera and objects) at 640x360 for 60 frames of each
shading, ``sculpture`` (a slow camera orbit, a moving occluder) at 640x360 for 24 fbm and 60 smooth
frames, and ``orbit`` at 1280x720 for 20 frames of each. Per frame, the full-resolution G-buffer is ray
cast (``data_gen.raycast.Renderer``), and for each factor ``f`` one low-resolution G-buffer with
the camera of :func:`tctorch.techniques.upsample.low_camera` at this frame's phase
(:func:`~tctorch.techniques.upsample.sample_phase`: the phase cycles through the ``f x f``
positions). The shading runs only at the low-resolution samples (``(W / f) (H / f)`` per frame);
the reference shades every full-resolution pixel. Two shadings: the fbm
:class:`tctorch.utils.shading.ExpensiveShader` (defaults: 12 octaves of texture, Lambert,
Blinn-Phong), and a smooth one (Lambert and ambient, no texture: the low-frequency signal the
method was made for); and on ``DEFAULT_DATASET_RUNS`` (``--dataset-runs``) the dataset's shading
model (``data_gen.shading_model.shade_frame``'s reference: ray-traced area-light visibility and AO,
``DATASET_SAMPLES`` rays each per shaded pixel, so the rays are cast only at the low-resolution
samples; the full-resolution reference casts them at every pixel and keeps its own Monte Carlo noise,
about 1/8 of one sample's). From the same low-resolution shading:

* ``bilinear`` / ``bicubic``: :func:`~tctorch.techniques.upsample.resize_upsample` (each sample at its
  real, phase-shifted position);
* ``spatial``: :func:`~tctorch.techniques.upsample.joint_bilateral_upsample`;
* ``temporal``: :class:`~tctorch.techniques.upsample.SpatioTemporalUpsampler` with
  ``spatial_filter=False`` (the shifting pattern reprojected; the nearest new sample where the cache
  has nothing);
* ``spatiotemporal``: :class:`~tctorch.techniques.upsample.SpatioTemporalUpsampler`.

Error: PSNR (peak 1) over the hit pixels, and over the just-disoccluded pixels (hit now, a miss of
the reprojection into the previous frame), pooled over the frames after the first ``f ** 2`` (the
temporal methods' start-up). Time per frame, CPU seconds of the process (all threads) and wall, median over
frames: ``shade`` (the low-resolution shading), ``upsample`` (the method). The held-still run
(first run's scene and size) repeats frame 0 for ``f ** 2 + HOLD_EXTRA`` frames (of the largest
factor); there, besides the PSNR over hit pixels, the largest ``|error|`` over *every* pixel (hit and
background) of each frame from the one completing the phase cycle on (``max_abs_after_cycle``): a
still view must converge everywhere, also in background gaps thinner than the low-resolution grid,
and stay there. Last,
:func:`joint_bilateral_upsample` 4x4 to 1920x1080 (a real orbit G-buffer) is timed on 1 and
``JBU_THREADS`` threads beside a copy of its output's bytes; the sequences run on ``--threads``
(default 1).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch

from benchmarks.common import RESULTS, cpu_facts, figure_path, machine_info, time_fn, write_result
from data_gen.dataset import DatasetSettings
from data_gen.shading_model import shade_frame
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.upsample import (
    SpatioTemporalUpsampler,
    joint_bilateral_upsample,
    low_camera,
    resize_upsample,
    sample_phase,
)
from tctorch.utils.metrics import mse
from tctorch.utils.shading import ExpensiveShader, lambert

FULL_LAYERS = ("hit", "depth", "normal", "object_id", "albedo", "object_coordinates", "position", "motion",
               "prev_depth")
LOW_LAYERS = ("hit", "depth", "normal", "object_id", "albedo", "object_coordinates", "position")
METHODS = ("bilinear", "bicubic", "spatial", "temporal", "spatiotemporal")
SUN = (0.4, 1.0, 0.3)  # world direction toward the light of the smooth shading
SMOOTH_AMBIENT = 0.15  # ambient irradiance of the smooth shading
JBU_THREADS = 2  # torch threads of the 1080p filter timing (the target is for 2 threads)
HOLD_EXTRA = 4  # held-still frames after the f^2 of a phase cycle: a pixel left unconverged flickers there


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def _psnr(se_sum: float, n: int) -> float:
    return 10.0 * math.log10(1.0 / (se_sum / n)) if n and se_sum > 0 else (math.inf if n else math.nan)


def run_sequence(scene, renderer, width, height, frames, factors, shader, log, hold=False,
                 variants: dict | None = None) -> dict:
    """Every method at every factor over ``frames`` frames (``hold``: frame 0 repeated).

    ``variants``: extra spatio-temporal points, name -> keyword overrides of SpatioTemporalSettings.
    """
    stream = FrameStream()
    variants = variants or {}
    methods = METHODS + tuple(variants)
    ups = {f: {"spatiotemporal": SpatioTemporalUpsampler(factor=f),
               "temporal": SpatioTemporalUpsampler(factor=f, spatial_filter=False),
               **{name: SpatioTemporalUpsampler(factor=f, **kw) for name, kw in variants.items()}}
           for f in factors}
    acc = {f: {m: {"se": 0.0, "n": 0, "se_dis": 0.0, "n_dis": 0, "up_cpu": [], "up_wall": [], "psnr": [],
                   "max_abs": []} for m in methods} for f in factors}
    shade_t = {f: {"cpu": [], "wall": []} for f in factors}
    full_t = {"cpu": [], "wall": []}
    held = {}  # hold: the frame's renders and shadings, made once (per phase for the low resolution)
    for k in range(frames):
        fk = 0 if hold else k
        cam = scene.camera(fk, width, height)
        prev_k = 0 if hold else fk - 1
        if "gb" not in held:
            gb = renderer.render(cam, scene.time(fk), prev=(scene.camera(prev_k, width, height),
                                                           scene.time(prev_k)), layers=FULL_LAYERS)
            ref, c, w = _timed(lambda: shader(gb, cam, fk))
            full_t["cpu"].append(c)
            full_t["wall"].append(w)
            if hold:
                held["gb"] = (gb, ref)
        else:
            gb, ref = held["gb"]
        frame = stream.next(gb, cam)
        taps = frame.taps(ReprojectSettings())
        disoccluded = None if taps is None else (gb.hit & ~taps.valid)
        for f in factors:
            lcam = low_camera(cam, f, sample_phase(k, f))
            key = (f, sample_phase(k, f))
            if key in held:
                lgb, low = held[key]
            else:
                lgb = renderer.render(lcam, scene.time(fk), layers=LOW_LAYERS)
                low, c, w = _timed(lambda: shader(lgb, lcam, fk))
                shade_t[f]["cpu"].append(c)
                shade_t[f]["wall"].append(w)
                if hold:
                    held[key] = (lgb, low)
            run = {
                "bilinear": lambda: resize_upsample(low, f, lcam, cam, "bilinear"),
                "bicubic": lambda: resize_upsample(low, f, lcam, cam, "bicubic"),
                "spatial": lambda: joint_bilateral_upsample(low, lgb, gb, f, lcam, cam),
                "temporal": lambda: ups[f]["temporal"].update(frame, low, lgb, lcam),
                "spatiotemporal": lambda: ups[f]["spatiotemporal"].update(frame, low, lgb, lcam),
                **{name: (lambda name=name: ups[f][name].update(frame, low, lgb, lcam)) for name in variants},
            }
            for m, fn in run.items():
                out, c, w = _timed(fn)
                a = acc[f][m]
                a["up_cpu"].append(c)
                a["up_wall"].append(w)
                err = float(mse(out, ref, gb.hit))
                a["psnr"].append(10.0 * math.log10(1.0 / err) if err > 0 else math.inf)
                a["max_abs"].append(float((out - ref).abs().amax()))  # every pixel, background too
                if k >= f * f:  # after the temporal methods' start-up
                    n = int(gb.hit.sum()) * out.shape[1]
                    a["se"] += err * n
                    a["n"] += n
                    if disoccluded is not None and bool(disoccluded.any()):
                        nd = int(disoccluded.sum()) * out.shape[1]
                        a["se_dis"] += float(mse(out, ref, disoccluded)) * nd
                        a["n_dis"] += nd
        log(f"frame {k}: " + ", ".join(f"f{f} {m} {acc[f][m]['psnr'][-1]:.1f}" for f in factors
                                       for m in ("spatial", "spatiotemporal")))
    res = {"full_shading_cpu_s": statistics.median(full_t["cpu"]),
           "full_shading_wall_s": statistics.median(full_t["wall"]),
           "full_samples": width * height, "factors": {}}
    for f in factors:
        r = {"samples_per_frame": (width // f) * (height // f),
             "shade_cpu_s": statistics.median(shade_t[f]["cpu"]),
             "shade_wall_s": statistics.median(shade_t[f]["wall"]), "methods": {}}
        for m in methods:
            a = acc[f][m]
            r["methods"][m] = {
                "psnr_hit": _psnr(a["se"], a["n"]), "psnr_disoccluded": _psnr(a["se_dis"], a["n_dis"]),
                "upsample_cpu_s": statistics.median(a["up_cpu"][1:] or a["up_cpu"]),
                "upsample_wall_s": statistics.median(a["up_wall"][1:] or a["up_wall"]),
                "psnr_per_frame": a["psnr"], "max_abs_per_frame": a["max_abs"],
                "max_abs_after_cycle": max(a["max_abs"][f * f - 1:], default=math.nan)}
        res["factors"][str(f)] = r
    return res


def time_1080p(scene, renderer, repeats: int, taps_list=(2, 4)) -> dict:
    """``joint_bilateral_upsample`` 4x4 to 1920x1080 on a real orbit frame, beside a copy of its output."""
    cam = scene.camera(0, 1920, 1080)
    gb = renderer.render(cam, scene.time(0), layers=("hit", "depth", "normal", "object_id"))
    lcam = low_camera(cam, 4, sample_phase(1, 4))
    lgb = renderer.render(lcam, scene.time(0), layers=("hit", "depth", "normal", "object_id"))
    low = torch.rand(1, 3, 270, 480, generator=torch.Generator().manual_seed(0))
    out = torch.empty(1, 3, 1080, 1920)
    src = torch.rand_like(out)
    res = {"threads": JBU_THREADS}
    before = torch.get_num_threads()
    for threads in sorted({1, JBU_THREADS}):
        torch.set_num_threads(threads)
        for taps in taps_list:
            t = time_fn(lambda taps=taps: joint_bilateral_upsample(low, lgb, gb, 4, lcam, cam, taps=taps),
                        warmup=1, repeats=repeats)
            res[f"taps{taps}_threads{threads}"] = {"median_s": t["median_s"], "min_s": t["min_s"],
                                                   "cpu_median_s": t["cpu_median_s"], "all_s": t["all_s"]}
        c = time_fn(lambda: out.copy_(src), warmup=1, repeats=repeats)
        res[f"copy_output_threads{threads}_median_s"] = c["median_s"]
    torch.set_num_threads(before)
    return res


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    marks = dict(zip(METHODS, "osD^v"))
    for ax, key, title in ((axes[0], "sequence", "fbm ExpensiveShader"), (axes[1], "smooth_sequence", "smooth")):
        seq = result[key]
        for f, r in seq["factors"].items():
            for m in METHODS:
                v = r["methods"][m]
                x = (r["shade_cpu_s"] + v["upsample_cpu_s"]) * 1e3
                ax.scatter(x, v["psnr_hit"], marker=marks[m], color="C0" if f == "2" else "C1")
                ax.annotate(f"{m} {f}x", (x, v["psnr_hit"]), fontsize=7)
        ax.axvline(seq["full_shading_cpu_s"] * 1e3, color="k", ls="--", label="full-resolution shading")
        ax.set_xscale("log")
        ax.set_xlabel("CPU ms per frame (shading + upsampling)")
        ax.set_ylabel("PSNR over hit pixels, dB")
        ax.set_title(f"{result['config']['scene']} {result['config']['width']}x{result['config']['height']}, {title}")
        ax.legend(fontsize=7)
    for f, r in result["held_still"]["factors"].items():
        for m in ("spatial", "temporal", "spatiotemporal"):
            p = [min(v, 100.0) for v in r["methods"][m]["psnr_per_frame"]]
            axes[2].plot(range(len(p)), p, label=f"{m} {f}x{f}", ls="-" if f == "4" else ":")
    axes[2].set_xlabel("frame (frame 0 held still)")
    axes[2].set_ylabel("PSNR, dB (100 = exact)")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


SIZES = {"640x360": (640, 360), "1280x720": (1280, 720)}


def _parse_runs(text: str) -> list[tuple[str, str, int, int]]:
    """``scene:WxH:fbm_frames:smooth_frames,...`` -> ``[(scene, size, fbm frames, smooth frames)]``."""
    runs = []
    for item in text.split(","):
        scene, size, nf, ns = item.split(":")
        if size not in SIZES:
            raise SystemExit(f"--runs: size {size!r} is not one of {', '.join(SIZES)}")
        runs.append((scene, size, int(nf), int(ns)))
    return runs


DEFAULT_RUNS = "orbit:640x360:60:60,sculpture:640x360:24:60,orbit:1280x720:20:20"
DEFAULT_DATASET_RUNS = "cornell:640x360:28"  # the dataset's shading (its area light and AO), fewer frames: rays
DATASET_SAMPLES = 64  # area-light samples and AO rays per shaded pixel (each): the reference's own noise is small


def _parse_dataset_runs(text: str) -> list[tuple[str, str, int]]:
    """``"scene:size:frames,..."`` -> ``[(scene, size, frames), ...]`` (sizes of ``SIZES``)."""
    out = []
    for item in filter(None, (x.strip() for x in text.split(","))):
        parts = item.split(":")
        if len(parts) != 3 or parts[1] not in SIZES or not parts[2].isdigit():
            raise SystemExit(f"--dataset-runs: expected scene:size:frames with a size of {sorted(SIZES)}, got {item!r}")
        out.append((parts[0], parts[1], int(parts[2])))
    return out


def dataset_runs(args, sizes, factors, log) -> dict:
    """The ``--dataset-runs`` sequences with the dataset's shading model (module notes)."""
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    out = {}
    for scene_name, size, nd in ([] if args.quick else _parse_dataset_runs(args.dataset_runs)):
        scene = get_scene(scene_name)
        renderer = Renderer(scene, threads=args.threads)
        width, height = sizes[size]
        settings = DatasetSettings()
        ao_distance = settings.ao_distance * renderer.scale

        def dataset(gb, cam, k, scene=scene, renderer=renderer, ao_distance=ao_distance, settings=settings):
            # the dataset's shading model (data_gen.shading_model): its rays only at this G-buffer's pixels
            return shade_frame(renderer, gb, scene.time(k), seed=0, frame=k, samples=DATASET_SAMPLES,
                               ao_distance=ao_distance, ambient=settings.ambient)["reference"]

        log(f"{scene_name}_{size}: dataset shading, {nd} frames")
        out[f"{scene_name}_{size}"] = {
            "scene": scene_name, "width": width, "height": height, "frames": nd, "samples": DATASET_SAMPLES,
            "sequence": run_sequence(scene, renderer, width, height, nd, factors, dataset, log)}
    return out


def _report_dataset(dataset_results: dict) -> None:
    for key, r in dataset_results.items():
        for f, fr in r["sequence"]["factors"].items():
            print(f"{key} dataset shading {f}x{f}: " + ", ".join(
                f"{m} {x['psnr_hit']:.2f} dB" for m, x in fr["methods"].items()))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="orbit 192x108, 18 frames, 2 repeats at 1080p (taps 2 only)")
    p.add_argument("--runs", default=DEFAULT_RUNS,
                   help="scene:size:fbm frames:smooth frames, comma-separated (sizes 640x360, 1280x720); the "
                        "first is the primary run (the held-still test, the overhead figure, the plot)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads of the sequences (1: on a shared 2-core box, 2 threads spin-wait for "
                        "each other and inflate CPU time); the 1080p filter timing uses JBU_THREADS")
    p.add_argument("--dataset-runs", default=DEFAULT_DATASET_RUNS,
                   help="scene:size:frames with the dataset's shading model (ray-traced AO and area-light "
                        "visibility, DATASET_SAMPLES each, only at the shaded pixels), comma-separated; '' for none")
    p.add_argument("--name", default=None, help="result file name (default upsample[_quick])")
    p.add_argument("--dataset-only", action="store_true",
                   help="run only the --dataset-runs and update them in the existing result file")
    p.add_argument("--jbu-only", action="store_true",
                   help="rerun only the 1080p filter timing and update it in the existing result file")
    args = p.parse_args(argv)
    result_name = args.name or ("upsample_quick" if args.quick else "upsample")
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    if args.jbu_only:
        name = result_name
        result = json.loads((RESULTS / f"{name}.json").read_text())
        scene = get_scene("orbit")
        result["jbu_1080p_4x4"] = time_1080p(scene, Renderer(scene, threads=2), 3 if args.quick else 7)
        result["jbu_1080p_4x4"]["machine"] = {**machine_info(), **cpu_facts()}
        print(result["jbu_1080p_4x4"])
        path = write_result(name, result)
        print(f"wrote {path}")
        return result

    torch.set_num_threads(args.threads)
    if args.quick:
        runs, sizes, repeats = [("orbit", "192x108", 18, 18)], {"192x108": (192, 108)}, 2
    else:
        runs, sizes, repeats = _parse_runs(args.runs), SIZES, 7
    factors = (2, 4)
    fbm = ExpensiveShader()
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    def expensive(gb, cam, k):
        return fbm.image(gb, cam)

    def smooth(gb, cam, k):  # low-frequency shading: ambient + one directional light, no texture
        return lambert(gb.normal, gb.albedo, light_dir=SUN, hit=gb.hit) + SMOOTH_AMBIENT * gb.albedo

    results = {}
    for i, (scene_name, size, nf, ns) in enumerate([] if args.dataset_only else runs):
        scene = get_scene(scene_name)
        renderer = Renderer(scene, threads=args.threads)
        width, height = sizes[size]
        key = f"{scene_name}_{size}"
        log(f"{key}: fbm {nf} frames, smooth {ns} frames")
        r = {"scene": scene_name, "width": width, "height": height, "frames": nf, "smooth_frames": ns,
             "sequence": run_sequence(scene, renderer, width, height, nf, factors, expensive, log),
             "smooth_sequence": run_sequence(scene, renderer, width, height, ns, factors, smooth, log)}
        if i == 0:
            r["held_still"] = run_sequence(scene, renderer, width, height, max(f * f for f in factors) + HOLD_EXTRA,
                                           factors, expensive, log, hold=True)
        results[key] = r
        # what is done so far, in its own file (a long run cut short keeps its finished runs)
        write_result(result_name + "_partial",
                     {"runs": results, "done": i + 1, "of": len(runs), "machine": {**machine_info(), **cpu_facts()}})
    dataset_results = dataset_runs(args, sizes, factors, log)
    if args.dataset_only:
        name = result_name
        result = json.loads((RESULTS / f"{name}.json").read_text())
        result["dataset_runs"] = dataset_results
        result["dataset_runs_machine"] = {**machine_info(), **cpu_facts()}
        print(f"wrote {write_result(name, result)}")
        _report_dataset(dataset_results)
        return result
    primary = results[f"{runs[0][0]}_{runs[0][1]}"]
    _report_dataset(dataset_results)
    scene = get_scene("orbit")
    jbu = time_1080p(scene, Renderer(scene, threads=args.threads), repeats, (2,) if args.quick else (2, 4))
    log(f"1080p joint_bilateral_upsample 4x4: {jbu}")
    seq = primary["sequence"]
    st4 = seq["factors"]["4"]["methods"]["spatiotemporal"]["upsample_cpu_s"]
    result = {"config": dict(scene=primary["scene"], width=primary["width"], height=primary["height"],
                             frames=primary["frames"], smooth_frames=primary["smooth_frames"],
                             runs=[list(r) for r in runs], factors=list(factors),
                             shader="ExpensiveShader() (fbm, 12 octaves)",
                             smooth_shader=f"lambert(sun {SUN}) + {SMOOTH_AMBIENT} albedo", threads=args.threads),
              "quick": args.quick, "sequence": seq, "smooth_sequence": primary["smooth_sequence"],
              "held_still": primary["held_still"], "runs": results, "dataset_runs": dataset_results,
              "jbu_1080p_4x4": jbu,
              "overhead_4x4_of_full_shading": st4 / seq["full_shading_cpu_s"],
              "machine": {**machine_info(), **cpu_facts()}}
    name = result_name
    path = write_result(name, result)
    (RESULTS / f"{name}_partial.json").unlink(missing_ok=True)  # the finished runs are all in the result
    plot(result, figure_path(name))
    for key, r in results.items():
        for title, sq in (("fbm", r["sequence"]), ("smooth", r["smooth_sequence"])) + (
                (("held still (fbm)", r["held_still"]),) if "held_still" in r else ()):
            for f, fr in sq["factors"].items():
                print(f"{key} {title}, factor {f}: {fr['samples_per_frame']} samples/frame, shade "
                      f"{fr['shade_cpu_s'] * 1e3:.1f} ms (full {sq['full_shading_cpu_s'] * 1e3:.1f} ms)")
                for m, v in fr["methods"].items():
                    still = f"  max |err| all px {v['max_abs_after_cycle']:.2e}" if sq is r.get("held_still") else ""
                    print(f"  {m:15s} PSNR hit {v['psnr_hit']:6.2f}  disoccluded {v['psnr_disoccluded']:6.2f}  "
                          f"upsample {v['upsample_cpu_s'] * 1e3:7.1f} ms  last frame {v['psnr_per_frame'][-1]:6.2f}"
                          + still)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
