"""Amortized sampling with the reprojection cache, in five steps.

A noisy 1-sample-per-pixel shading of the animated `orbit` scene is accumulated over frames by
`tctorch.ReprojectionCache`: each frame, the history is reprojected with the
renderer's exact motion vectors, disoccluded pixels restart, and the rest are blended with an
exponential moving average. The error against the noise-free shading drops by about
sqrt(N_alpha) where the history holds, and stays at the 1-sample level where it does not.

Run: .venv/bin/python examples/reproject_cache.py [--size 160x120] [--frames 16]
"""

from __future__ import annotations

import argparse

import torch

from data_gen.raycast import Renderer, render_sequence
from data_gen.scenes import get_scene
from tctorch import FrameStream, ReprojectionCache
from tctorch.core.accumulate import AccumulateSettings, equivalent_samples
from tctorch.utils.metrics import rmse
from tctorch.utils.shading import lambert

NOISE_SIGMA = 0.25  # standard deviation of the per-pixel noise added to the clean shading
SUN = (0.4, 1.0, 0.3)  # world direction toward a directional light


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--alpha", type=float, default=0.1)
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))

    # 1. A scene and a renderer: the Embree scenes are built once, moving objects are traced in
    #    their own object space, so nothing is re-uploaded per frame.
    scene = get_scene("orbit")
    renderer = Renderer(scene, threads=2)

    # 2. A cache (buffers allocated at the first sample, history length n per pixel:
    #    alpha_eff = max(alpha, 1/n), the first frames are an exact running mean) and a stream
    #    that links each frame to the one before (G-buffer, camera, the shared taps).
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=args.alpha))
    stream = FrameStream()
    gen = torch.Generator().manual_seed(0)

    rows = []
    for k, camera, gb in render_sequence(scene, args.frames, width, height, renderer=renderer):
        # 3. The signal: clean Lambert shading, and a noisy 1-sample estimate of it.
        clean = lambert(gb.normal, gb.albedo, light_dir=SUN, hit=gb.hit)
        noise = NOISE_SIGMA * torch.randn(clean.shape, generator=gen)
        noisy = torch.where(gb.hit, clean + noise, clean)

        # 4. One call per frame: reproject (motion, depth, normal and id tests), blend.
        stable = cache.update(stream.next(gb, camera), noisy)

        # 5. Measure: error of the 1-sample image and of the accumulated one, and the hit rate.
        hit = gb.hit
        rows.append(dict(frame=k, noisy=float(rmse(noisy, clean, hit)), stable=float(rmse(stable, clean, hit)),
                         hit_rate=float((cache.valid & hit).sum() / hit.sum().clamp_min(1))))
        print(f"frame {k:2d}: RMSE noisy {rows[-1]['noisy']:.4f}  stable {rows[-1]['stable']:.4f}  "
              f"history hits {rows[-1]['hit_rate']:.1%}")
    print(f"N_alpha = {equivalent_samples(args.alpha):.0f} equivalent samples at alpha = {args.alpha}")
    return dict(rows=rows)


if __name__ == "__main__":
    main()
