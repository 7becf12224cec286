"""Amortized supersampling against no AA, jittered reprojection and 4x4 supersampling, vs 64 spp.

Run:  .venv/bin/python -m benchmarks.supersample [--quick] [--frames N] [--width W] [--height H]

The sequence: data_gen's ``orbit`` scene (orbiting camera, moving objects), G-buffers ray cast
with Embree (data_gen.raycast.Renderer), shaded with the procedural 3D checker of
tctorch.shading on object coordinates (hard edges: aliases badly at one sample per pixel).
Per frame, every method renders and shades its own samples:

* ``no_aa``: one sample at each pixel centre.
* ``jittered_reprojection``: one Halton(2,3)-jittered sample per pixel blended into a
  tctorch.accumulate.ReprojectionCache (alpha 0.1, bilinear history; the "plain jittered
  reprojection" baseline, which blurs).
* ``ss4x4``: 16 samples per pixel at the centres of a 4x4 grid of strata (one render at 4x the
  resolution, box-averaged).
* ``amortized[...]``: tctorch.supersample.AmortizedSupersampler, one sample per pixel, for a few
  settings (the defaults first).
* ground truth: 64 samples per pixel (8x8 strata centres, one render at 8x the resolution).

Measured per method: RMSE / PSNR / SSIM against the ground truth per frame (reported: the mean
over frames after the first ``WARMUP_FRAMES``, and over all frames), flicker beyond the
reference's own change (tctorch.metrics.temporal_flicker with ``reference``), shader calls per
pixel (the shading cost), and seconds per frame (median over frames) of render + shade +
filter, and of the filter alone. The machine is shared with other jobs: absolute times are
noisy; compare methods within one run.

Results: benchmarks/results/supersample.json and supersample.png.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch import Camera
from tctorch.accumulate import AccumulateSettings, ReprojectionCache
from tctorch.camera import halton_jitter
from tctorch.metrics import psnr, rmse, ssim, temporal_flicker
from tctorch.shading import checker
from tctorch.supersample import AmortizedSupersampler, SupersampleSettings

CHECKER_FREQUENCY = 3.0  # cells per world unit on object coordinates: 2-6 px cells at 160x120 in 'orbit'
WARMUP_FRAMES = 8  # frames before the histories have settled (two full 4-frame jitter cycles)
TAA_ALPHA = 0.1  # jittered-reprojection baseline weight (the usual TAA range 0.04-0.1)
GT_FACTOR = 8  # ground truth: 8 x 8 samples per pixel
SS_FACTOR = 4  # the brute-force baseline: 4 x 4 samples per pixel
AMORTIZED_VARIANTS = {  # name -> SupersampleSettings keywords (defaults first)
    "amortized": {},
    "amortized_tau_b_0.01": dict(blur_tolerance=0.01),
    "amortized_tau_b_0.2": dict(blur_tolerance=0.2),
    "amortized_alpha_0.5": dict(alpha=0.5),
    "amortized_no_history": dict(alpha=1.0, blur_tolerance=None, signal_tolerance=None),
    "amortized_no_bounds": dict(blur_tolerance=None, signal_tolerance=None),
    "amortized_2x2_grid": dict(quadrant_jitter=0.0),
}


def scaled_camera(cam: Camera, factor: int) -> Camera:
    """The camera rendering ``factor`` x the resolution (same view): its pixel (a, b) block is pixel (i, j)."""
    k = cam.intrinsics.clone()
    k[:, :2] *= factor
    return Camera.from_matrices(k, cam.view_from_world, cam.width * factor, cam.height * factor)


def shade(gb):
    """The checker on object coordinates, 0 at background: ``(B, 3, H, W)``."""
    return checker(gb.object_coordinates, CHECKER_FREQUENCY, hit=gb.hit)


def box_down(img: torch.Tensor, factor: int) -> torch.Tensor:
    return torch.nn.functional.avg_pool2d(img, factor)


def run(args) -> dict:
    torch.manual_seed(0)
    scene = get_scene("orbit")
    renderer = Renderer(scene)
    w, h, frames = args.width, args.height, args.frames

    def cam(k, jitter=(0.0, 0.0)):
        return scene.camera(k, w, h, jitter)

    def render(k, jitter=(0.0, 0.0)):
        return renderer.render(cam(k, jitter), scene.time(k), prev=(cam(k - 1), scene.time(k - 1)))

    t0 = time.perf_counter()
    gts = [box_down(shade(renderer.render(scaled_camera(cam(k), GT_FACTOR), scene.time(k))), GT_FACTOR)
           for k in range(frames)]
    gt_seconds = time.perf_counter() - t0

    def ss4(k):
        return box_down(shade(renderer.render(scaled_camera(cam(k), SS_FACTOR), scene.time(k))), SS_FACTOR)

    methods = {
        "no_aa": dict(calls=1, make=lambda: None, step=lambda st, k: (shade(render(k)), 0.0)),
        "ss4x4": dict(calls=SS_FACTOR ** 2, make=lambda: None, step=lambda st, k: (ss4(k), 0.0)),
    }

    def taa_step(cache, k):
        gb = render(k, halton_jitter(k))
        s = shade(gb)
        f0 = time.perf_counter()
        out = cache.update(s, gb).clone()
        return out, time.perf_counter() - f0

    methods["jittered_reprojection"] = dict(
        calls=1, make=lambda: ReprojectionCache(3, h, w, accumulate=AccumulateSettings(alpha=TAA_ALPHA, moments=False)),
        step=taa_step)

    def amortized_step(ss, k):
        gb = render(k, ss.next_jitter())
        s = shade(gb)
        f0 = time.perf_counter()
        out = ss.update(s, gb)
        return out, time.perf_counter() - f0

    variants = dict(list(AMORTIZED_VARIANTS.items())[:2]) if args.quick else AMORTIZED_VARIANTS
    for name, kw in variants.items():
        methods[name] = dict(calls=1, settings=kw,
                             make=(lambda kw=kw: AmortizedSupersampler(3, h, w, settings=SupersampleSettings(**kw))),
                             step=amortized_step)

    results = {}
    images = {}
    for name, m in methods.items():
        state = m["make"]()
        outs, secs, filt = [], [], []
        for k in range(frames):
            t1 = time.perf_counter()
            out, f = m["step"](state, k)
            secs.append(time.perf_counter() - t1)
            filt.append(f)
            outs.append(out)
        seq = torch.cat(outs)
        ref = torch.cat(gts)
        e = rmse(seq, ref, reduction="none")
        p = psnr(seq, ref, reduction="none")
        sm = ssim(seq, ref, reduction="none")
        late = slice(min(WARMUP_FRAMES, frames - 1), None)
        results[name] = {
            "shader_calls_per_pixel": m["calls"],
            "settings": m.get("settings"),
            "rmse": float(e[late].mean()), "rmse_all_frames": float(e.mean()),
            "psnr_db": float(p[late].mean()), "ssim": float(sm[late].mean()),
            "flicker_beyond_reference": float(temporal_flicker(seq[late], reference=ref[late])),
            "rmse_per_frame": e.tolist(),
            "seconds_per_frame": statistics.median(secs),
            "filter_seconds_per_frame": statistics.median(filt),
        }
        images[name] = seq[-1]
        print(f"{name:24s} rmse {results[name]['rmse']:.4f}  psnr {results[name]['psnr_db']:.2f} dB  "
              f"ssim {results[name]['ssim']:.3f}  calls/px {m['calls']:2d}  "
              f"{results[name]['seconds_per_frame'] * 1e3:7.1f} ms/frame (filter {results[name]['filter_seconds_per_frame'] * 1e3:.1f})",
              flush=True)
    images["ground_truth"] = gts[-1][0]
    a, s4 = results["amortized"], results["ss4x4"]
    summary = {
        "amortized_over_ss4x4_rmse": a["rmse"] / s4["rmse"],
        "amortized_over_ss4x4_shading_cost": a["shader_calls_per_pixel"] / s4["shader_calls_per_pixel"],
        "amortized_over_ss4x4_seconds": a["seconds_per_frame"] / s4["seconds_per_frame"],
        "amortized_over_no_aa_rmse": a["rmse"] / results["no_aa"]["rmse"],
        "amortized_over_jittered_reprojection_rmse": a["rmse"] / results["jittered_reprojection"]["rmse"],
        "target_met": bool(a["rmse"] < s4["rmse"] and a["shader_calls_per_pixel"] <= s4["shader_calls_per_pixel"] / 5),
    }
    return dict(config=dict(width=w, height=h, frames=frames, scene="orbit", checker_frequency=CHECKER_FREQUENCY,
                            warmup_frames=WARMUP_FRAMES, gt_samples=GT_FACTOR ** 2, gt_seconds=gt_seconds,
                            quick=args.quick),
                methods=results, summary=summary, machine=machine_info()), images


def plot(result: dict, images: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in result["methods"]]
    fig = plt.figure(figsize=(15, 8.5), layout="constrained")
    ax = fig.add_subplot(2, 3, 1)
    for n in names:
        r = result["methods"][n]
        ax.scatter(r["seconds_per_frame"] * 1e3, r["rmse"], s=40)
        ax.annotate(f"{n} ({r['shader_calls_per_pixel']}/px)", (r["seconds_per_frame"] * 1e3, r["rmse"]), fontsize=7)
    ax.set_xlabel("ms per frame (render + shade + filter)")
    ax.set_ylabel(f"RMSE vs {result['config']['gt_samples']} spp")
    ax.set_title("time vs error")
    ax = fig.add_subplot(2, 3, 2)
    for n in names:
        ax.plot(result["methods"][n]["rmse_per_frame"], label=n)
    ax.set_xlabel("frame")
    ax.set_ylabel("RMSE")
    ax.legend(fontsize=7)
    ax.set_title("error per frame")
    show = ["ground_truth", "no_aa", "jittered_reprojection", "ss4x4"]
    show = show + ["amortized"]
    for i, n in enumerate(show[:4]):
        ax = fig.add_subplot(2, 4, 5 + i)
        ax.imshow(images[n].permute(1, 2, 0).clamp(0, 1).pow(1 / 2.2).numpy(), interpolation="nearest")
        ax.set_title(n, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(2, 3, 3)
    ax.imshow(images["amortized"].permute(1, 2, 0).clamp(0, 1).pow(1 / 2.2).numpy(), interpolation="nearest")
    ax.set_title("amortized (last frame)", fontsize=9)
    ax.axis("off")
    fig.suptitle(f"Amortized supersampling, {result['config']['width']}x{result['config']['height']}, "
                 f"{result['config']['frames']} frames, checker shader (threads {result['machine']['torch_threads']})")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small images, few frames (< 60 s)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared 2-core box two threads wait on each other)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    d = (96, 72, 16) if args.quick else (160, 120, 60)
    args.width = args.width or d[0]
    args.height = args.height or d[1]
    args.frames = args.frames or d[2]
    result, images = run(args)
    name = "supersample_quick" if args.quick else "supersample"
    write_result(name, result)
    plot(result, images, figure_path(name))
    print(result["summary"])


if __name__ == "__main__":
    main()
