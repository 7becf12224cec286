"""Temporal SSAO on the sculpture: accumulate screen-space AO over frames, compare with ray tracing.

    .venv/bin/python examples/ssao_temporal.py [--width 320 --height 180 --frames 16 --out out/ssao_temporal]

Prints, per frame, the RMSE against the ray-traced AO of plain SSAO (32 samples) and of TSSAO
(8 new samples per frame), and writes under ``--out`` the last frame's ray-traced AO, SSAO,
TSSAO and TSSAO's per-pixel sample count (white = n_max), as PNGs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from data_gen.raycast import Renderer, render_sequence
from data_gen.reference import ambient_occlusion
from data_gen.scenes import get_scene
from tctorch.core.frame import FrameStream
from tctorch.techniques.ssao import ssao
from tctorch.techniques.tssao import TemporalSSAO, TSSAOSettings


def save_png(path: Path, image: torch.Tensor) -> None:
    """Write a ``(1, 1, H, W)`` AO image (1 = occluded) as an 8-bit PNG, occlusion dark."""
    x = (1.0 - image[0, 0].clamp(0.0, 1.0)).numpy()
    Image.fromarray((x * 255.0 + 0.5).astype(np.uint8)).save(path)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=180)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--subdivisions", type=int, default=7, help="sculpture detail (8: 1.3 M triangles)")
    p.add_argument("--rays", type=int, default=64, help="ray-traced reference rays per pixel")
    p.add_argument("--radius", type=float, default=0.5, help="AO radius, world units")
    p.add_argument("--out", default="out/ssao_temporal")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    # 1. The scene: a creased sculpture, an occluder orbiting it, a slowly orbiting camera.
    scene = get_scene("sculpture", subdivisions=a.subdivisions)
    renderer = Renderer(scene, threads=2)

    # 2. TSSAO keeps the accumulated AO and sample count per pixel between frames. Its sampler
    #    uses the same radius as the reference's max_distance, so both estimate the same AO.
    #    The stream links each frame to the one before (the previous G-buffer and camera).
    tssao = TemporalSSAO(TSSAOSettings(samples=8, radius=a.radius))
    stream = FrameStream()

    rows = []
    for k, camera, gbuffer in render_sequence(scene, a.frames, a.width, a.height, renderer=renderer):
        # 3. Ground truth for this frame: cosine-weighted rays, blocked within the radius.
        ref = ambient_occlusion(renderer, gbuffer, scene.time(k), rays=a.rays, max_distance=a.radius)

        # 4. Plain SSAO from the depth buffer and normals, 32 samples, from scratch every frame.
        plain = ssao(gbuffer.depth, camera, gbuffer.geometric_normal, samples=32, radius=a.radius)

        # 5. TSSAO: 8 new samples, the history reprojected through the motion vectors; pixels the
        #    occluder disoccluded or moved near restart, the undersampled ones are filtered.
        temporal = tssao.update(stream.next(gbuffer, camera))

        hit = gbuffer.hit
        row = {"frame": k,
               "ssao32_rmse": float(((plain - ref)[hit] ** 2).mean().sqrt()),
               "tssao8_rmse": float(((temporal - ref)[hit] ** 2).mean().sqrt()),
               "mean_samples": float(tssao.samples[hit].mean())}
        rows.append(row)
        print(f"frame {k:3d}: SSAO-32 RMSE {row['ssao32_rmse']:.4f}   TSSAO-8 RMSE {row['tssao8_rmse']:.4f}"
              f"   mean n {row['mean_samples']:.0f}")

    # 6. The last frame as images.
    save_png(out / "reference.png", ref)
    save_png(out / "ssao32.png", plain)
    save_png(out / "tssao8.png", temporal)
    save_png(out / "samples.png", 1.0 - tssao.samples / tssao.settings.max_samples)
    return {"frames": rows, "out": str(out)}


if __name__ == "__main__":
    main()
