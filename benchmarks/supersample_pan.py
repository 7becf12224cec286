"""Registration bias of amortized supersampling under a pure pan: the error source that is not blur.

Run:  .venv/bin/python -m benchmarks.supersample_pan [--quick]

An orthographic camera pans across a plane at a constant ``v`` pixels per frame; the plane is
shaded with its world x coordinate in pixel units (a linear ramp), so every correct box filter
returns the value at the pixel centre, blur changes nothing, and any error is a misplacement:
``bias`` is the mean of (output - centre value) in pixels, ``rmse`` its spread, over the pixels
away from the image edges (new content enters on the right). tctorch.techniques.supersample's defaults,
and, on the 2x2 jitter grid, ``alpha`` 1 (no history: each buffer holds its last sample,
reprojected up to three frames) and 0.1 with the bounds off, are run for several ``v``.

What it shows (2026-12-14): on the 2x2 grid half-pixel pans are exact; at 0.25 px/frame every
output is -0.125 px off even with ``alpha`` 1: the tent radius is one fine-grid spacing, so once the four
buffers' grids are shifted by different fractional displacements a target can get zero weight
from every buffer, and the fallback is the current sample, taken at another quadrant. At 0.3
px/frame the valid entries can all lie on one side of the target; with a long history the
content drifts (``alpha`` 0.1: ~0.8 px after 40 frames). The defaults (in-quadrant jitter, bounds
on) stay within ~0.25 px because the blur bound keeps ``alpha`` high. This is the first thing to fix for
amortized supersampling in motion (see benchmarks/supersample.py's docstring).

Results: benchmarks/results/supersample_pan.json and supersample_pan.png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from benchmarks.common import figure_path, machine_info, write_result

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tctorch"))

from tctorch import Camera, look_at
from tctorch.core.frame import FrameStream
from tctorch.techniques.supersample import AmortizedSupersampler, SupersampleSettings

from analytic import AnalyticScene, Plane

EXTENT = 4.0  # world units spanned by the image height
EDGE = 8  # px left out at every image edge (16 on the right, where new content enters)
VARIANTS = {  # name -> SupersampleSettings keywords
    "defaults": {},
    # on the 2x2 grid (no in-quadrant jitter) a correct reconstruction is exact: what remains is the method's
    "grid_alpha_1_no_history": dict(alpha=1.0, max_length=1.0, blur_tolerance=None, signal_tolerance=None,
                                    quadrant_jitter=0.0),
    "grid_alpha_0.1_no_bounds": dict(alpha=0.1, max_length=10.0, blur_tolerance=None, signal_tolerance=None,
                                     quadrant_jitter=0.0),
}


def run(width: int, height: int, frames: int, speeds) -> dict:
    scene = AnalyticScene([Plane((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), 0)])
    px = EXTENT / height  # world units per pixel

    def cam_at(t: int, v: float) -> Camera:
        x = v * t * px
        return Camera.orthographic_from_extent(EXTENT, width, height,
                                               look_at((x, 0.0, 0.0), (x, 0.0, 5.0), up=(0.0, -1.0, 0.0)))

    def shade(gb):
        return (gb.position[:, :1] / px).expand(-1, 3, -1, -1)

    out = {}
    for name, kw in VARIANTS.items():
        rows = []
        for v in speeds:
            ss, stream = AmortizedSupersampler(SupersampleSettings(**kw), dtype=torch.float64), FrameStream()
            bias = []
            for t in range(frames):
                gb = scene.render(cam_at(t, v).with_jitter(ss.next_jitter()), 0.0, prev=(cam_at(t - 1, v), 0.0),
                                  dtype=torch.float64)
                img = ss.update(stream.next(gb), shade(gb))
                ref = shade(scene.render(cam_at(t, v), 0.0, dtype=torch.float64))
                bias.append((img - ref)[..., EDGE:-EDGE, EDGE:-2 * EDGE])
            last = bias[-1]
            rows.append(dict(speed_px_per_frame=v, bias_px=float(last.mean()), rmse_px=float(last.pow(2).mean().sqrt()),
                             bias_px_per_frame=[float(b.mean()) for b in bias]))
            print(f"{name:22s} v {v:.2f} px/frame: bias {rows[-1]['bias_px']:+.3f} px, "
                  f"rmse {rows[-1]['rmse_px']:.3f} px",
                  flush=True)
        out[name] = rows
    return out


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["variants"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4), layout="constrained", squeeze=False)
    for ax, name in zip(axes[0], names):
        for row in result["variants"][name]:
            ax.plot(row["bias_px_per_frame"], label=f"v = {row['speed_px_per_frame']} px/frame")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(name)
        ax.set_xlabel("frame")
        ax.set_ylabel("mean misplacement, px")
        ax.legend(fontsize=7)
    fig.suptitle("Amortized supersampling under a pure pan (linear ramp: any error is registration)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and speeds (< 60 s)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    w, h, frames = 64, 48, (16 if args.quick else 40)
    speeds = (0.25, 0.5) if args.quick else (0.1, 0.25, 0.3, 0.5, 0.7)
    result = dict(config=dict(width=w, height=h, frames=frames, speeds=list(speeds), quick=args.quick),
                  variants=run(w, h, frames, speeds), machine=machine_info())
    name = "supersample_pan_quick" if args.quick else "supersample_pan"
    write_result(name, result)
    plot(result, figure_path(name))


if __name__ == "__main__":
    main()
