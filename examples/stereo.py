"""Stereo through the reprojection cache: shade the left eye, build the right eye from it.

    .venv/bin/python examples/stereo.py [--width 480 --height 270 --baseline 0.25 --out out/stereo]

Writes under ``--out``: both eyes, the brute-force right eye, the cached right eye in the two
modes, their error images (|cached - brute force| x 8, as in Nehab et al. 2007) and the hit/miss
mask (green: fetched from the left eye, red: reshaded, black: background).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch.techniques.multipass import (
    MultipassSettings,
    error_image,
    hit_mask_image,
    shade_view,
    stereo,
    stereo_camera,
)
from tctorch.utils.metrics import psnr
from tctorch.utils.shading import ExpensiveShader

GAMMA = 2.2  # display encoding of the linear images (an sRGB approximation)


def save_png(path: Path, image: torch.Tensor, linear: bool = True) -> None:
    """Write a ``(1, C, H, W)`` image in [0, 1] (C = 1 or 3) as an 8-bit PNG."""
    x = image[0].detach().clamp(0.0, 1.0)
    if linear:
        x = x ** (1.0 / GAMMA)
    a = (x.expand(3, -1, -1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
    Image.fromarray(a).save(path)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=270)
    p.add_argument("--baseline", type=float, default=0.25, help="eye separation, world units")
    p.add_argument("--scene", default="static")
    p.add_argument("--octaves", type=int, default=12, help="fbm octaves of the shader (its cost)")
    p.add_argument("--out", default="out/stereo")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    # 1. A scene, its renderer, and the two eyes: the right one moved along the left's view x.
    scene = get_scene(a.scene)
    renderer = Renderer(scene, threads=2)
    t = 0.0
    left = scene.camera_path.camera(t, a.width, a.height)
    right = stereo_camera(left, a.baseline)

    # 2. One G-buffer per eye. The right eye's motion points into the left view (prev = left).
    gl = renderer.render(left, t, prev=(left, t))
    gr = renderer.render(right, t, prev=(left, t))

    # 3. An expensive shader: 12-octave fbm texture x Lambert (view-independent) + Blinn-Phong.
    shader = ExpensiveShader(octaves=a.octaves)

    # 4. Brute force: shade the right eye from scratch (the reference and the cost to beat).
    brute = shade_view(shader, gr, right)

    # 5. Through the cache, in both modes. "full" reuses the whole left-eye shading, highlights
    #    included (wrong for the right eye); "split" reuses the view-independent part only and
    #    recomputes the highlight per eye.
    results = {}
    for mode in ("full", "split"):
        r = stereo(shader, gl, gr, left, right, MultipassSettings(mode=mode))
        results[f"{mode}_psnr_db"] = float(psnr(r.right, brute, mask=gr.hit, data_range=1.0))
        results["hit_rate"] = r.hit_rate
        save_png(out / f"right_{mode}.png", r.right)
        save_png(out / f"error_{mode}.png", error_image(r.right, brute), linear=False)
    save_png(out / "left.png", r.left)
    save_png(out / "right_brute_force.png", brute)
    save_png(out / "hit_mask.png", hit_mask_image(r.valid, gr.hit), linear=False)

    # 6. What it bought: the hit rate (pixels fetched instead of shaded) and the error of each
    #    mode (timings: benchmarks/multipass.py).
    print(f"right eye: {100 * results['hit_rate']:.1f}% of the foreground fetched from the left eye")
    for mode in ("full", "split"):
        print(f"  {mode:5s}: PSNR vs brute force {results[f'{mode}_psnr_db']:.1f} dB")
    print(f"images in {out}/")
    return results


if __name__ == "__main__":
    main()
