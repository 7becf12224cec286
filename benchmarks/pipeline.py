"""FramePipeline: every skip on against every skip off, in the same run, on the ``static`` and ``orbit``
scenes with TemporalSSAO and the reprojection cache of an expensive shader.

Run:  .venv/bin/python -m benchmarks.pipeline [--quick]

Per scene the G-buffers (Embree, data_gen) are rendered once; then the same frames go through two
pipelines, ``{"ao": TemporalSSAO}`` plus a cache of the shader below:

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

Writes benchmarks/results/pipeline.json (``--quick``: pipeline_quick.json, 192x108, 24 frames).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from benchmarks.common import write_result
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.pipeline import FramePipeline
from tctorch.techniques.tssao import TemporalSSAO
from tctorch.utils.metrics import psnr
from tctorch.utils.shading import fbm

SCENES = ("static", "orbit")
FULL = dict(width=640, height=360, frames=60)
QUICK = dict(width=192, height=108, frames=24)
CAP = 8.0  # frames: the cache's history cap (a pixel at the cap may count as converged)
DITHER = 0.002  # sample units: per-frame noise of the shader (a standard error to estimate)
OCTAVES = 8
LIGHT = torch.tensor([0.3, -0.8, -0.5])


def shade_rows(rows: dict, frame_index: int) -> torch.Tensor:
    """``(N, 3)`` the shader on ``(N, C)`` rows of position and normal (noise-free without the dither)."""
    p, n = rows["position"].float(), rows["normal"].float()
    tex = fbm(p, octaves=OCTAVES, frequency=2.0)
    light = LIGHT / LIGHT.norm()
    diffuse = (n * light).sum(-1, keepdim=True).clamp_min(0.0)
    base = (0.2 + 0.8 * diffuse) * tex * torch.tensor([0.9, 0.7, 0.5])
    if frame_index < 0:
        return base
    g = torch.Generator().manual_seed(frame_index)
    return base + DITHER * torch.randn(base.shape, generator=g)


def render(scene_name: str, cfg: dict):
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene(scene_name)
    renderer = Renderer(scene, threads=2)
    frames = []
    for f in range(cfg["frames"]):
        cam = scene.camera(f, cfg["width"], cfg["height"])
        prev = scene.camera(max(f - 1, 0), cfg["width"], cfg["height"])
        frames.append((renderer.render(cam, scene.time(f), prev=(prev, scene.time(max(f - 1, 0)))), cam))
    return frames


def full_image(gb) -> torch.Tensor:
    """``(B, 3, H, W)`` the noise-free shader at every pixel (0 at background)."""
    b, h, w = gb.shape
    rows = {k: getattr(gb, k).permute(0, 2, 3, 1).reshape(-1, getattr(gb, k).shape[1]) for k in ("position", "normal")}
    img = shade_rows(rows, -1).reshape(b, h, w, 3).permute(0, 3, 1, 2)
    return torch.where(gb.hit, img, 0.0)


def run(frames, skips: bool) -> dict:
    kw = {} if skips else dict(static=False, camera_only=False, converged=False)
    pipe = FramePipeline({"ao": TemporalSSAO(samples=8)},
                         cache=ReprojectionCache(accumulate=AccumulateSettings(alpha=0.1, max_length=CAP)), **kw)
    per_frame, shaded, taps, quality = [], [], [], []
    for f, (gb, cam) in enumerate(frames):
        t0 = time.perf_counter()
        pipe.begin(gb, cam)
        out = torch.zeros(1, 3, *gb.shape[1:])
        pipe.shade(lambda rows, pix, f=f: shade_rows(rows, f), out, layers=("position", "normal"))
        res = pipe.finish(out)
        per_frame.append(time.perf_counter() - t0)
        rec = pipe.record
        shaded.append(rec.shaded)
        taps.append(rec.tap_sets)
        if f >= CAP:
            quality.append(float(psnr(torch.where(gb.hit, res["cache"], 0.0), full_image(gb))))
    recs = pipe.records[1:]
    steps = {k: statistics.median(r.seconds[k] for r in recs) for k in recs[0].seconds}
    steady = int(2 * CAP)  # frames from which every still pixel has had time to converge
    return dict(frame_s=statistics.median(per_frame[1:]), steps_s=steps, shaded_mean=statistics.mean(shaded[1:]),
                shaded_steady=statistics.mean(shaded[steady:]), frame_steady_s=statistics.median(per_frame[steady:]),
                pixels=recs[0].pixels, tap_sets=sorted(set(taps[1:])), psnr_db=statistics.mean(quality),
                scene_static=sorted({str(r.scene_static) for r in recs}),
                skipped=sorted({k for r in recs for k in r.skipped}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="192x108, 24 frames")
    args = ap.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    torch.manual_seed(0)
    result = {"command": "python -m benchmarks.pipeline" + (" --quick" if args.quick else ""), "config": cfg,
              "scenes": {}}
    for name in SCENES:
        frames = render(name, cfg)
        on, off = run(frames, True), run(frames, False)
        result["scenes"][name] = {
            "on": on, "off": off,
            "shaded_ratio_off_over_on": off["shaded_mean"] / max(on["shaded_mean"], 1.0),
            "steady_shaded_ratio_off_over_on": off["shaded_steady"] / max(on["shaded_steady"], 1.0),
            "psnr_on_minus_off_db": on["psnr_db"] - off["psnr_db"],
            "time_ratio_on_over_off": on["frame_s"] / off["frame_s"]}
        for mode, r in (("on", on), ("off", off)):
            print(f"{name:7s} skips {mode:3s}: {r['frame_s'] * 1e3:8.1f} ms/frame ({r['frame_steady_s'] * 1e3:.1f} "
                  f"from frame {int(2 * CAP)}), shaded {r['shaded_mean']:9.0f} ({r['shaded_steady']:.0f}) of "
                  f"{r['pixels']} px, PSNR {r['psnr_db']:.2f} dB, tap sets {r['tap_sets']}, "
                  f"steps {', '.join(f'{k} {v * 1e3:.1f} ms' for k, v in r['steps_s'].items())}")
    s, o = result["scenes"]["static"], result["scenes"]["orbit"]
    targets = {
        "static cost with skips <= 0.1 x orbit's": s["on"]["frame_steady_s"] / o["on"]["frame_steady_s"],
        "orbit shaded pixels off / on >= 1.5": o["steady_shaded_ratio_off_over_on"],
        "orbit |PSNR on - off| < 0.1 dB": abs(o["psnr_on_minus_off_db"]),
    }
    passed = {"static cost with skips <= 0.1 x orbit's": lambda v: v <= 0.1,
              "orbit shaded pixels off / on >= 1.5": lambda v: v >= 1.5,
              "orbit |PSNR on - off| < 0.1 dB": lambda v: v < 0.1}
    result["targets"] = {k: dict(value=v, passed=passed[k](v)) for k, v in targets.items()}
    for k, v in result["targets"].items():
        print(f"{'PASS' if v['passed'] else 'FAIL'}  {k}: {v['value']:.3g}")
    print(f"wrote {write_result('pipeline_quick' if args.quick else 'pipeline', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
