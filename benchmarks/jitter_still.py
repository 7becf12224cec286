"""TemporalSSAO on the still frames of the supersampling pipeline: the work on the unkept pixels only against
the passes over the whole image, in the same run.

Run:  .venv/bin/python -m benchmarks.jitter_still [--quick] [--threads 1]

The ``static`` scene of benchmarks/pipeline.py from its still camera, rendered with the supersampler's jitter
schedule (``subpixel_jitter(frame, 1)``, Embree), goes through two TemporalSSAO of the pipeline's settings
(``samples=8``, ``max_samples=128``, ``scene_static=True`` as the pipeline's static frames are): one with the
restricted still path (``TemporalSSAO._restrict_unkept``: a frame that keeps most hit pixels prepares the
planes in one light pass and the lists of the unkept pixels only, and runs the running mean and the
convergence filter there), one with the whole-image passes (the path before it). Both get the same frames
in lockstep, alternating which runs first; their outputs are checked equal bit for bit every frame. Reported:
the median CPU time of ``update`` over the steady frames (from frame ``STEADY``, when the still pixels are at the cap),
the median of the per-frame ratios and the ratio of the medians, the pixels kept and the hit pixels.

Writes benchmarks/results/jitter_still.json and .png (``--quick``: jitter_still_quick.*, 192x108).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from tctorch.core.frame import FrameStream
from tctorch.techniques.supersample import subpixel_jitter
from tctorch.techniques.tssao import TemporalSSAO

FULL = dict(width=640, height=360, frames=32)
QUICK = dict(width=192, height=108, frames=32)
STEADY = 24  # frames: 8 samples per frame reach the cap of 128 after 16; the pixels whose history a jitter
#             shift restarted in those frames reach it some frames later
AO_SAMPLES, AO_MAX_SAMPLES = 8, 128  # benchmarks/pipeline.py's TSSAO


def render(cfg: dict) -> list:
    """``[(G-buffer, camera)]`` of the still ``static`` scene, jittered by the supersampler's schedule."""
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene("static")
    renderer = Renderer(scene, threads=2)
    w, h = cfg["width"], cfg["height"]
    prev = scene.camera(0, w, h)
    return [(renderer.render(cam, scene.time(0), prev=(prev, scene.time(0))), cam)
            for cam in (scene.camera(0, w, h, subpixel_jitter(f, 1.0)) for f in range(cfg["frames"]))]


def run(frames: list) -> dict:
    sides = {}
    for name, restrict in (("restricted", True), ("whole", False)):
        t = TemporalSSAO(samples=AO_SAMPLES, max_samples=AO_MAX_SAMPLES)
        t._restrict_unkept = restrict
        sides[name] = dict(technique=t, stream=FrameStream(), cpu=[], reused=[])
    for f, (gb, cam) in enumerate(frames):
        order = list(sides) if f % 2 == 0 else list(sides)[::-1]
        outs = {}
        for name in order:
            s = sides[name]
            frame = s["stream"].next(gb, cam, scene_static=True)
            c0 = time.process_time()
            outs[name] = s["technique"].update(frame)
            s["cpu"].append(time.process_time() - c0)
            s["reused"].append(s["technique"].reused)
        if not torch.equal(outs["restricted"], outs["whole"]):
            raise AssertionError(f"frame {f}: the restricted path's AO differs from the whole-image passes'")
    steady = {n: s["cpu"][STEADY:] for n, s in sides.items()}
    med = {n: statistics.median(v) for n, v in steady.items()}
    ratios = [w / r for w, r in zip(steady["whole"], steady["restricted"], strict=True)]
    return dict(
        cpu_steady_s=med, cpu_per_frame_s={n: s["cpu"] for n, s in sides.items()},
        speedup_ratio_of_medians=med["whole"] / med["restricted"], speedup_median_of_ratios=statistics.median(ratios),
        kept_steady=statistics.median(sides["restricted"]["reused"][STEADY:]),
        hit_pixels=int(frames[-1][0].hit.sum()), outputs_equal=True)


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, v in result["cpu_per_frame_s"].items():
        ax.plot([x * 1e3 for x in v], label=f"{name} (median {result['cpu_steady_s'][name] * 1e3:.1f} ms from frame "
                                             f"{STEADY})")
    ax.axvline(STEADY, color="grey", lw=0.5)
    ax.set_xlabel("frame")
    ax.set_ylabel("TemporalSSAO.update CPU ms")
    ax.set_title(f"still jittered static scene, {result['config']['width']}x{result['config']['height']}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="192x108")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (1 on a shared machine)")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = QUICK if args.quick else FULL
    result = run(render(cfg))
    result.update(config=cfg, threads=torch.get_num_threads(), machine=machine_info(),
                  command="python -m benchmarks.jitter_still" + (" --quick" if args.quick else "")
                  + (f" --threads {args.threads}" if args.threads is not None else ""))
    m = result["cpu_steady_s"]
    print(f"TSSAO on still jittered frames ({cfg['width']}x{cfg['height']}): restricted "
          f"{m['restricted'] * 1e3:.2f} ms, whole image {m['whole'] * 1e3:.2f} ms CPU per steady frame; speedup "
          f"{result['speedup_ratio_of_medians']:.2f}x "
          f"(median of ratios {result['speedup_median_of_ratios']:.2f}x); kept {result['kept_steady']:.0f} of "
          f"{result['hit_pixels']} hit pixels; outputs equal")
    name = "jitter_still_quick" if args.quick else "jitter_still"
    print(f"wrote {write_result(name, result)}")
    plot(result, figure_path(name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
