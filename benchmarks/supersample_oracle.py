"""The ceiling of one-sample-per-pixel history on benchmarks/supersample.py's sequence: a perfect cache.

Run:  .venv/bin/python -m benchmarks.supersample_oracle [--quick] [--shader checker|fbm] [--stride S]

Question: is "amortized supersampling below the 4x4 stratified error, in motion" reachable by any
method that shades one jittered sample per pixel per frame? The oracle here is the best such a
cache could know: it keeps **every** sample of the last N frames (the same jitter sequence as
tctorch.techniques.supersample.AmortizedSupersampler, in-quadrant jitter 1), registers each one **exactly**
in the current frame (its object-space hit point moved by that object's rigid transform and
projected by the current camera; background samples by their ray direction), keeps it only where
it is **exactly visible** (the current 8x-resolution render shows the same object at that point,
depth within ``VISIBLE_DEPTH_TOLERANCE``), and integrates with nearest-sample (Voronoi)
quadrature: each of a pixel's 8x8 ground-truth sub-sample positions takes the value of the
nearest registered sample. No blur, no drift, no disocclusion guesswork — only where the samples
happen to lie. Reported per N (frames of memory) beside 4x4 stratified supersampling and the
amortized supersampler itself, on the same frames, split into silhouette pixels (more than one
surface among the 64 ground-truth sub-samples) and the rest.

Control (``held_still``): the same oracle with frame 0 held still, where the jitter keeps the
samples stratified, reaches the plain mean of its samples (checker: 0.015 at the last frame, as
benchmarks/supersample.py's ``static_view`` measures), so the quadrature is not what limits it.
Sanity checks recorded under ``checks``: the current frame's own samples register to their pixel
centre + jitter (max error in px) and are all visible; the share of last frame's samples visible.

Findings (2026-12-14, 160x120, 60 frames, frames 8..56 every 8th; RMSE vs 64 spp):

    in motion            N=4     N=16    all     4x4 strat.  amortized
    checker              0.068   0.043   0.037   0.0235      0.080
    fbm                  0.0115  0.0090  0.0085  0.0032      0.0265
    held still, last frame (57 frames of samples): oracle 0.0153 / 0.0019, 4x4 0.0234 / 0.0032

In motion even a perfect cache stays 1.6x (checker) / 2.7x (fbm) above 4x4 stratified: samples
that land where the motion puts them converge like unstructured points, not like a stratified
grid. The jitter sequence barely matters (all frames, checker: Halton(2, 3) over the pixel 0.036,
uniform random 0.037, the supersampler's quadrant sequence 0.037), and a Monte-Carlo check of
straight edges through a pixel agrees (coverage RMSE of Voronoi quadrature with 16 uniform
points 0.062, 32 points 0.036; 4x4 strata centres 0.032). Silhouettes: 3 % of the pixels; fbm's
error there is 0.040 for the oracle, 0.014 for 4x4. So "below 4x4 in motion at one sample per
pixel" is out of reach on this sequence for any reprojection cache; held still it is met. Where
the amortized supersampler stands against the ceiling (2.2x / 3.1x the oracle with all frames,
about the oracle with 4-5 frames of memory) is what is left to gain.
Checks: current samples register to their centre + jitter within 2.6e-5 px (float32 object
coordinates); >= 99.76 % of them pass the visibility test (the rest lie within one 1/8 px
render cell of a silhouette); 98.7 % of last frame's samples are visible.

Results: benchmarks/results/supersample_oracle.json and .png (``--shader fbm``: *_fbm.*).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

import benchmarks.supersample as bs
from benchmarks.common import figure_path, machine_info, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch.core.camera import transform_points, transform_vectors
from tctorch.core.frame import FrameStream
from tctorch.techniques.supersample import AmortizedSupersampler, subpixel_jitter

VISIBLE_DEPTH_TOLERANCE = 0.02  # relative view depth: a registered sample is visible if the 8x render is this close
#                                 (same object)
MEMORIES = (1, 4, 8, 16, 32)  # frames of samples the oracle keeps (plus "all")
QUADRANT_JITTER = 1.0  # the amortized supersampler's default in-quadrant jitter: the same samples it shades


def frame_samples(renderer, scene, k: int, w: int, h: int, jitter, k_prev: int) -> dict:
    """The one-sample-per-pixel render of frame ``k``: per hit sample its object-space point,
    object id and shaded value; per background sample its world ray direction (value 0)."""
    cam = scene.camera(k, w, h, jitter)
    gb = renderer.render(cam, scene.time(k), prev=(scene.camera(k_prev, w, h), scene.time(k_prev)))
    val = bs.shade(gb)[0].permute(1, 2, 0).reshape(-1, 3).double()
    hit = gb.hit[0, 0].reshape(-1)
    oc = gb.object_coordinates[0].permute(1, 2, 0).reshape(-1, 3).double()
    oid = gb.object_id[0, 0].reshape(-1)
    dirs = transform_vectors(cam.world_from_view[0],
                             cam.ray_directions_view(jittered=True, dtype=torch.float64).reshape(-1, 3))
    return dict(oc=oc[hit], id=oid[hit], val=val[hit], bg_dir=dirs[~hit], jitter=jitter)


def _fine_index(uv: torch.Tensor, z: torch.Tensor, w: int, h: int, f: int):
    """Fine-render pixel of each image position ``uv`` (N, 2) px, and whether it lies in the image."""
    fi = torch.floor(uv * f).long()
    inside = (fi[:, 0] >= 0) & (fi[:, 0] < f * w) & (fi[:, 1] >= 0) & (fi[:, 1] < f * h) & (z > 0)
    fi = torch.stack((fi[:, 0].clamp(0, f * w - 1), fi[:, 1].clamp(0, f * h - 1)), 1)
    return fi, inside


def register(rec: dict, scene, cam, t: float, fine, w: int, h: int, f: int):
    """Positions (N, 2) px in ``cam``'s image, values (N, 3) of ``rec``'s samples visible at time ``t``."""
    fid, fhit, fdep = fine
    wpos = torch.empty_like(rec["oc"])
    for o in rec["id"].unique().tolist():
        m = rec["id"] == o
        wpos[m] = transform_points(torch.tensor(scene.world_from_object(int(o), t)), rec["oc"][m])
    uv, z = cam.world_to_pixel(wpos[None])
    uv, z = uv[0], z[0]
    fi, inside = _fine_index(uv, z, w, h, f)
    at = (fi[:, 1], fi[:, 0])
    vis = inside & (fid[at] == rec["id"]) & ((fdep[at] - z).abs() <= VISIBLE_DEPTH_TOLERANCE * z)
    dv = transform_vectors(cam.view_from_world[0], rec["bg_dir"])
    buv, bz = cam.view_to_pixel(dv[None])
    buv, bz = buv[0], bz[0]
    bi, binside = _fine_index(buv, bz, w, h, f)
    bvis = binside & ~fhit[bi[:, 1], bi[:, 0]]
    pos = torch.cat((uv[vis], buv[bvis]))
    val = torch.cat((rec["val"][vis], torch.zeros(int(bvis.sum()), 3, dtype=torch.float64)))
    return pos, val, int(vis.sum()), int(rec["id"].numel())


def voronoi_estimate(pos: torch.Tensor, val: torch.Tensor, w: int, h: int, f: int) -> torch.Tensor:
    """``(3, H, W)``: each pixel's mean over its f x f sub-sample centres of the nearest sample's value."""
    g = (torch.arange(f * w, dtype=torch.float64) + 0.5) / f, (torch.arange(f * h, dtype=torch.float64) + 0.5) / f
    fy, fx = torch.meshgrid(g[1], g[0], indexing="ij")
    _, nearest = cKDTree(pos.numpy()).query(np.stack((fx.reshape(-1).numpy(), fy.reshape(-1).numpy()), 1), workers=-1)
    est = val[torch.from_numpy(nearest)].reshape(f * h, f * w, 3).permute(2, 0, 1)
    return torch.nn.functional.avg_pool2d(est[None], f)[0]


def run(args, renderer, scene, hold: bool = False) -> dict:
    """The oracle, 4x4 and amortized supersampling over the sequence (``hold``: frame 0 held still)."""
    w, h, frames, f = args.width, args.height, args.frames, bs.GT_FACTOR
    fr = (lambda k: 0) if hold else (lambda k: k)  # the scene frame shown at step k
    memories = [m for m in MEMORIES if m < frames] + [frames]
    jit = [subpixel_jitter(k, QUADRANT_JITTER) for k in range(frames)]
    recs = [frame_samples(renderer, scene, fr(k), w, h, jit[k], fr(k - 1)) for k in range(frames)]
    # the amortized supersampler on the same samples (its own renders: identical jitter sequence)
    ss, stream = AmortizedSupersampler(), FrameStream()
    amortized = []
    for k in range(frames):
        gb = renderer.render(scene.camera(fr(k), w, h, ss.next_jitter()), scene.time(fr(k)),
                             prev=(scene.camera(fr(k - 1), w, h), scene.time(fr(k - 1))))
        amortized.append(ss.update(stream.next(gb), bs.shade(gb))[0].double())
    evaluated = list(range(bs.WARMUP_FRAMES, frames, args.stride))
    sq = {f"oracle_N{m}" if m < frames else "oracle_all": [] for m in memories}
    sq.update(ss4x4=[], amortized=[])
    sil_sq = {k: [] for k in sq}
    int_sq = {k: [] for k in sq}
    sil_share, self_err, self_vis, prev_vis = [], [], [], []
    t0 = time.process_time()
    for t in evaluated:
        cam = scene.camera(fr(t), w, h)
        g8 = renderer.render(bs.scaled_camera(cam, f), scene.time(fr(t)))
        gt = bs.box_down(bs.shade(g8), f)[0].double()
        fid = torch.where(g8.hit, g8.object_id, -1)[0, 0]
        fine = (fid, g8.hit[0, 0], torch.where(g8.hit, g8.depth, float("inf"))[0, 0].double())
        ids = fid.double()[None, None]
        sil = (torch.nn.functional.max_pool2d(ids, f) != -torch.nn.functional.max_pool2d(-ids, f))[0, 0]
        sil_share.append(float(sil.double().mean()))
        per_age = []
        for s in range(max(0, t - frames + 1), t + 1):
            pos, val, nvis, nhit = register(recs[s], scene, cam, scene.time(fr(t)), fine, w, h, f)
            per_age.append((t - s, pos, val))
            if s == t:  # the current samples must land on their pixel centre + jitter
                hit_pos = pos[:nvis]
                centre = torch.floor(hit_pos) + 0.5 + torch.tensor(jit[t], dtype=torch.float64)
                self_err.append(float((hit_pos - centre).abs().max()) if nvis else 0.0)
                self_vis.append(nvis / max(nhit, 1))
            if s == t - 1:
                prev_vis.append(nvis / max(nhit, 1))
        est = {}
        for m in memories:
            keep = [(p, v) for age, p, v in per_age if age < m]
            est[f"oracle_N{m}" if m < frames else "oracle_all"] = voronoi_estimate(
                torch.cat([p for p, _ in keep]), torch.cat([v for _, v in keep]), w, h, f)
        est["ss4x4"] = bs.box_down(bs.shade(renderer.render(bs.scaled_camera(cam, bs.SS_FACTOR), scene.time(fr(t)))),
                                   bs.SS_FACTOR)[0].double()
        est["amortized"] = amortized[t]
        for name, e in est.items():
            e2 = ((e - gt) ** 2).mean(0)
            sq[name].append(float(e2.mean()))
            sil_sq[name].append(float(e2[sil].sum()))
            int_sq[name].append(float(e2[~sil].sum()))
        print(f"{'held still ' if hold else ''}frame {t}: "
              + "  ".join(f"{n} {v[-1] ** 0.5:.4f}" for n, v in sq.items()), flush=True)
    n_sil = sum(sil_share) * w * h
    n_int = len(evaluated) * w * h - n_sil
    methods = {name: dict(rmse=float(np.mean(v)) ** 0.5, rmse_per_frame=[x ** 0.5 for x in v],
                          rmse_silhouette=(sum(sil_sq[name]) / max(n_sil, 1)) ** 0.5,
                          rmse_interior=(sum(int_sq[name]) / max(n_int, 1)) ** 0.5,
                          silhouette_error_share=sum(sil_sq[name]) / max(sum(sil_sq[name]) + sum(int_sq[name]), 1e-30))
               for name, v in sq.items()}
    tag = "held still: " if hold else ""
    for name, r in methods.items():
        print(f"{tag}{name:14s} rmse {r['rmse']:.4f}  silhouettes {r['rmse_silhouette']:.4f} "
              f"({r['silhouette_error_share']:.0%} of the error)  interior {r['rmse_interior']:.4f}")
    best = min((n for n in methods if n.startswith("oracle")), key=lambda n: methods[n]["rmse"])
    summary = dict(best_oracle=best, best_oracle_rmse=methods[best]["rmse"], ss4x4_rmse=methods["ss4x4"]["rmse"],
                   best_oracle_over_ss4x4=methods[best]["rmse"] / methods["ss4x4"]["rmse"],
                   amortized_over_best_oracle=methods["amortized"]["rmse"] / methods[best]["rmse"],
                   motion_target_reachable_at_1spp=bool(methods[best]["rmse"] < methods["ss4x4"]["rmse"]))
    checks = dict(current_samples_max_registration_error_px=max(self_err),
                  current_samples_visible_share_min=min(self_vis),
                  previous_frame_samples_visible_share_mean=float(np.mean(prev_vis)) if prev_vis else None)
    print(f"{tag}checks:", checks)
    print(f"{tag}summary:", summary)
    return dict(evaluated_frames=evaluated, seconds=time.process_time() - t0, methods=methods,
                silhouette_pixel_share=float(np.mean(sil_share)), checks=checks, summary=summary)


def benchmark(args) -> dict:
    scene = get_scene("orbit")
    renderer = Renderer(scene)
    result = run(args, renderer, scene)
    # the control: held still the same quadrature must reach the plain mean of the stratified
    # samples (benchmarks/supersample.py static_view), so what limits the moving case is where the
    # samples lie, not how they are integrated
    held = run(args, renderer, scene, hold=True)
    result["held_still"] = {n: dict(rmse=r["rmse"], rmse_last_frame=r["rmse_per_frame"][-1])
                            for n, r in held["methods"].items()}
    result["config"] = dict(width=args.width, height=args.height, frames=args.frames, stride=args.stride,
                            evaluated_frames=result.pop("evaluated_frames"), shader=bs.SHADER,
                            quadrant_jitter=QUADRANT_JITTER, gt_samples=bs.GT_FACTOR ** 2,
                            visible_depth_tolerance=VISIBLE_DEPTH_TOLERANCE, quick=args.quick,
                            seconds=result.pop("seconds") + held["seconds"])
    result["machine"] = machine_info()
    return result


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = result["methods"]
    oracles = [n for n in m if n.startswith("oracle")]
    mem = [int(n[len("oracle_N"):]) if n != "oracle_all" else result["config"]["frames"] for n in oracles]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    ax = axes[0]
    ax.plot(mem, [m[n]["rmse"] for n in oracles], "o-", label="oracle (perfect cache), all pixels")
    ax.plot(mem, [m[n]["rmse_interior"] for n in oracles], "s--", label="oracle, non-silhouette pixels")
    for name, style in (("ss4x4", "r"), ("amortized", "g")):
        ax.axhline(m[name]["rmse"], color=style, label=f"{name} ({m[name]['rmse']:.4f})")
    hs = result["held_still"]["oracle_all"]["rmse_last_frame"]
    ax.axhline(hs, color="0.5", ls=":", label=f"oracle, all frames, held still (last frame {hs:.4f})")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("frames of samples kept (1 sample / pixel / frame)")
    ax.set_ylabel(f"RMSE vs {result['config']['gt_samples']} spp")
    ax.set_title("a perfect 1-spp cache vs 4x4 stratified, in motion")
    ax.legend(fontsize=8)
    ax = axes[1]
    names = ["ss4x4", "amortized"] + oracles
    x = np.arange(len(names))
    ax.bar(x - 0.2, [m[n]["rmse_interior"] for n in names], 0.4, label="non-silhouette pixels")
    ax.bar(x + 0.2, [m[n]["rmse_silhouette"] for n in names], 0.4,
           label=f"silhouette pixels ({result['silhouette_pixel_share']:.1%})")
    ax.set_xticks(x, names, rotation=30, fontsize=8)
    ax.set_ylabel("RMSE")
    ax.legend(fontsize=8)
    ax.set_title("where the error is")
    fig.suptitle(f"orbit {result['config']['width']}x{result['config']['height']}, "
                 f"{result['config']['shader']} shader, "
                 f"frames {result['config']['evaluated_frames'][0]}..{result['config']['evaluated_frames'][-1]}")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small images, few frames (< 60 s)")
    ap.add_argument("--shader", choices=("checker", "fbm"), default="checker")
    ap.add_argument("--stride", type=int, default=None,
                    help="evaluate every S-th frame after the warm-up (default 8; quick 4)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.width, args.height, args.frames = (96, 72, 16) if args.quick else (160, 120, 60)
    args.stride = args.stride or (4 if args.quick else 8)
    bs.SHADER = args.shader
    result = benchmark(args)
    name = (("supersample_oracle_quick" if args.quick else "supersample_oracle")
            + ("" if args.shader == "checker" else "_" + args.shader))
    write_result(name, result)
    plot(result, figure_path(name))


if __name__ == "__main__":
    main()
