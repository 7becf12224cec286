"""Convergence and speed of the ray-traced ground truth (data_gen.reference).

For one frame of the ``sculpture`` scene (AO) and of the ``orbit`` scene (area-light shadow),
sweeps the rays per pixel and records, per count: seconds (median of repeats after a warm-up),
rays per second, and the RMS error over hit pixels against a high-count result of the same
estimator (other seed). The documented bound is ``0.5 / sqrt(n)``; the fitted log-log slope
shows the stratified patterns' actual rate (-0.5 for independent samples).

    .venv/bin/python -m benchmarks.reference            # full: 1.3 M-triangle sculpture, 160x120
    .venv/bin/python -m benchmarks.reference --quick    # < 60 s: smaller mesh and image

Writes ``benchmarks/results/reference.json`` and ``reference.png`` (``reference_quick.*`` with
``--quick``). Timings on a shared machine are noisy; compare the counts with each other, within
one run.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from benchmarks.common import figure_path, time_fn, write_result
from data_gen.raycast import Renderer, render_sequence
from data_gen.reference import ambient_occlusion, area_shadow
from data_gen.scene import RectLight
from data_gen.scenes import get_scene

AO_DISTANCE = 1.0  # world units, as the demo report


def sweep(name, estimate, counts, reference_count, hit, repeats):
    t0 = time.perf_counter()
    ref = estimate(reference_count, 12345)
    ref_s = time.perf_counter() - t0
    n_hit = int(hit.sum())
    rows = []
    for n in counts:
        timing = time_fn(lambda: estimate(n, 1), warmup=1, repeats=repeats)
        est = estimate(n, 1)
        rms = float(((est - ref)[hit] ** 2).mean().sqrt())
        rows.append(dict(rays=n, median_s=timing["median_s"], rays_per_s=n * n_hit / timing["median_s"],
                         rms_error=rms, bound=0.5 / math.sqrt(n)))
        print(f"{name:10s} n={n:5d}  {timing['median_s'] * 1e3:8.1f} ms  "
              f"{n * n_hit / timing['median_s'] / 1e6:6.2f} Mrays/s  rms {rms:.5f}  bound {0.5 / math.sqrt(n):.5f}")
    slope = float(np.polyfit(np.log([r["rays"] for r in rows]), np.log([r["rms_error"] for r in rows]), 1)[0])
    return dict(rows=rows, reference_rays=reference_count, reference_seconds=ref_s, hit_pixels=n_hit,
                loglog_slope=slope)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small mesh and image, fewer counts (< 60 s)")
    args = ap.parse_args(argv)
    if args.quick:
        w, h, subdiv, counts, ref_n, repeats = 96, 72, 6, [4, 16, 64, 256], 2048, 1
        area_counts, area_ref = [4, 16, 64, 256], 2304
    else:
        w, h, subdiv, counts, ref_n, repeats = 160, 120, 8, [4, 8, 16, 32, 64, 128, 256, 512, 1024], 8192, 3
        area_counts, area_ref = [4, 16, 64, 256, 1024], 9216

    sculpt = get_scene("sculpture", subdivisions=subdiv)
    t0 = time.perf_counter()
    r_s = Renderer(sculpt, threads=2)
    build_s = time.perf_counter() - t0
    (_, _, gb_s), = render_sequence(sculpt, 1, w, h, renderer=r_s)
    ao = sweep("AO", lambda n, seed: ambient_occlusion(r_s, gb_s, 0.0, rays=n, max_distance=AO_DISTANCE, seed=seed),
               counts, ref_n, gb_s.hit, repeats)

    orbit = get_scene("orbit")
    r_o = Renderer(orbit, threads=2)
    (_, _, gb_o), = render_sequence(orbit, 1, w, h, renderer=r_o)
    light = next(li for li in orbit.lights if isinstance(li, RectLight))
    area = sweep("area", lambda n, seed: area_shadow(r_o, gb_o, light, 0.0, samples=n, seed=seed),
                 area_counts, area_ref, gb_o.hit, repeats)

    result = dict(size=[w, h], quick=args.quick, ao_scene=dict(name="sculpture", subdivisions=subdiv,
                  triangles=sum(len(o.mesh.faces) for o in sculpt.objects), build_seconds=build_s),
                  ao_max_distance=AO_DISTANCE, ambient_occlusion=ao, area_shadow=area,
                  note="timings on a shared 2-core machine are noisy; errors are deterministic (seeded)")
    name = "reference_quick" if args.quick else "reference"  # a quick run never overwrites the full results
    path = write_result(name, result)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for label, res in (("AO (sculpture)", ao), ("area shadow (orbit)", area)):
        n = [r["rays"] for r in res["rows"]]
        a1.loglog(n, [r["rms_error"] for r in res["rows"]], "o-", label=f"{label}, slope {res['loglog_slope']:.2f}")
        a2.loglog(n, [r["median_s"] for r in res["rows"]], "o-", label=label)
    nn = np.array(sorted(set(counts) | set(area_counts)), dtype=float)
    a1.loglog(nn, 0.5 / np.sqrt(nn), "k--", label="documented bound 0.5/sqrt(n)")
    a1.set_xlabel("rays per pixel"), a1.set_ylabel("RMS error vs high-count result"), a1.legend(fontsize=8)
    a2.set_xlabel("rays per pixel"), a2.set_ylabel(f"seconds per frame ({w}x{h})"), a2.legend(fontsize=8)
    fig.suptitle(f"ray-traced references, {torch.get_num_threads()} torch threads, 2 ray-casting threads, "
                 f"load average {os.getloadavg()[0]:.1f} (timings noisy when > 2)")
    fig.tight_layout()
    fig.savefig(figure_path(name), dpi=110)
    print(f"wrote {path} and {figure_path(name)}")


if __name__ == "__main__":
    main()
