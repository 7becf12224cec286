"""Amortized supersampling against no AA, jittered reprojection and 4x4 supersampling, vs 64 spp.

Run:  .venv/bin/python -m benchmarks.supersample [--quick] [--frames N] [--width W] [--height H]

The sequence: data_gen's ``orbit`` scene (orbiting camera, moving objects), G-buffers ray cast
with Embree (data_gen.raycast.Renderer), shaded with the procedural 3D checker of
tctorch.utils.shading on object coordinates (hard edges: aliases badly at one sample per pixel).
Per frame, every method renders and shades its own samples:

* ``no_aa``: one sample at each pixel centre.
* ``jittered_reprojection``: one Halton(2,3)-jittered sample per pixel blended into a
  tctorch.core.cache.ReprojectionCache (alpha 0.1, bilinear history; the "plain jittered
  reprojection" baseline, which blurs).
* ``taa[...]``: tctorch.techniques.taa.TemporalAA, the TAA every engine ships: the same Halton
  jitter and history as ``jittered_reprojection``, plus the history clipped to the 3x3 neighbourhood
  of the current samples in YCoCg (variance box, Salvi 2016, or min/max, Karis 2014), swept over
  alpha and the clip (``TAA_VARIANTS``); ``summary`` names the best in motion and compares with it.
* ``ss4x4``: 16 samples per pixel at the centres of a 4x4 grid of strata (one render at 4x the
  resolution, box-averaged).
* ``amortized[...]``: tctorch.techniques.supersample.AmortizedSupersampler, one sample per pixel, for a few
  settings (the defaults first).
* ground truth: 64 samples per pixel (8x8 strata centres, one render at 8x the resolution).

Measured per method: RMSE / PSNR / SSIM against the ground truth per frame (reported: the mean
over frames after the first ``WARMUP_FRAMES``, and over all frames), flicker beyond the
reference's own change (tctorch.utils.metrics.temporal_flicker with ``reference``), shader calls per
pixel (the shading cost), and CPU seconds per frame (time.process_time, median over frames) of render + shade +
filter, and of the filter alone. The machine is shared with other jobs: absolute times are
noisy; compare methods within one run.

Fairness (measured, recorded under ``scene_stats`` and ``rmse_by_cell_px``): at 160x120 the
checker cell is 3.4 px at the median pixel (5%: 0.44 px, 95%: 6.9 px) and the motion is 0.69
px/frame at the median (95%: 1.18), i.e. moderate motion and detail mostly resolvable by the 2x2
cache (only ~4% of pixels have cells below its 0.5 px Nyquist limit, holding ~17% of the
amortized method's squared error). So the default row is kept as it was. Its hard edges are the
worst case for a blur-bounded cache, so ``--shader fbm`` (smooth value-noise detail, the kind of
procedural shader Yang et al. evaluate) is the second row: results/supersample_fbm.json/.png.
Ground truth and methods use one filter: 64 spp box over the pixel; ss4x4 is a 16-sample box,
amortized outputs the mean of its four quadrant estimates (a box over the pixel as well).
``static_view``: frame 0 held still, where history should converge to the mean of its own samples.
``lighting_step``: the same, its shading scaled by 0.8 from the middle frame on (a light dimmed, nothing moved):
how fast each history follows a change of the signal that no motion vector flags.

Findings (checker, 2026-12-14): held still, amortized reaches 0.019 after 60 frames (4x4: 0.023;
plain mean of its own samples: 0.0146; without the signal bound it is that mean exactly). In
motion it stays at 0.079, 3.3x the 4x4 error: ``amortized_no_bounds`` (0.135) shows the cause,
the blur of resampling the history every update; the blur bound keeps alpha high, so it acts
like 2x2 supersampling of the last frames (``amortized_no_history`` 0.091); and the tent
reconstruction misplaces content once the buffers' grids shift (benchmarks/supersample_pan.py). A prototype that
keeps the last N raw frames and resamples each sample once (chained displacements, a per-pixel
Jacobian correction of the sample offsets, other objects' samples through neighbour chains,
nearest-sample quadrature on a 4x4 grid) reached 0.060 at N = 16 and ~3 s per frame: better but
nowhere near 0.024; random sample offsets after motion converge like random, not stratified,
sampling, and chained displacements drift ~0.01 px/frame without the Jacobian term.
The ceiling (benchmarks/supersample_oracle.py): a perfect cache — every past sample registered
exactly, exact visibility, nearest-sample quadrature — reaches 0.037 (checker) / 0.0085 (fbm) in
motion, still above 4x4's 0.024 / 0.0032: below 4x4 in motion is out of reach at one sample per
pixel on this sequence; we are at about the oracle with 4-5 frames of memory.

The defaults (issue 17: "the defaults should be the best measured setting, or say why not";
checker, 2026-12-17, ``static_view`` now holds the in-motion winners too): in motion
``amortized_2x2_grid_alpha_0.5`` 0.0694, ``amortized_2x2_grid`` 0.0726, ``amortized_jitter_0.5``
0.0739, ``amortized_alpha_0.5`` 0.0760 beat the defaults' 0.0786, but held still they reach
0.0653 / 0.0653 / 0.0364 / 0.0407 against the defaults' 0.0192 (the fixed grid repeats four
samples; a high alpha forgets what a still view accumulated). No setting wins both, so the
defaults stay the best held-still setting (and within 13 % of the best in motion).

The blur tolerance (2026-12-18): tau_b acts where the displacements are fractional, so it is chosen in motion
(held still it moves the result a little only because these frames' motion vectors carry the jitter shift:
0.0194 against 0.0192 on the checker at 0.03 and 0.05). Swept over 0.005-0.05 px^2 on both shaders at 160x120
and 320x240 (the same sequence, benchmarks.supersample's methods; scratch runs, the neighbours kept as rows):
0.03 is the best on the checker at both sizes (0.0760 / 0.0670 against 0.0777 / 0.0684 at the former 0.05) and
within 1.3 % of the best (0.02) on fbm (0.01863 / 0.01541 against 0.01966 / 0.01613); 0.01 loses on the checker
(0.0808 / 0.0708). The default is 0.03; the rows ``amortized_tau_b_*`` keep the sweep's neighbours in each run.

The signal bound's restart (2026-12-18, ``lighting_step``): without it what is left of a change below
tau_eps gets in at alpha_min, ~80 frames held still. ``signal_restart`` caps a detected change's history length at
(1 / a - 1) ``signal_restart_keep``; with tau_eps 0.05 and radius 2 (``amortized_no_restart`` keeps the former 0.1,
radius 1, no restart). The fraction kept, swept on the torch path at 160x120 (scratch runs; the light step's mean
RMSE over the 15 frames after / the last frame; held still at frame 59; in motion every setting within 0.3 % of
0.0760 checker, equal on fbm):

| keep | checker held still | checker after / last | fbm held still | fbm after / last |
|---|---|---|---|---|
| 1 | 0.0151 | 0.0488 / 0.0265 | 0.00286 | 0.0440 / 0.0221 |
| 0.5 | 0.0156 | 0.0455 / 0.0249 | 0.00286 | 0.0357 / 0.0172 |
| 0.25 | 0.0162 | 0.0442 / 0.0243 | 0.00285 | 0.0293 / 0.0143 |
| 0 | 0.0181 | 0.0427 / 0.0238 | 0.00286 | 0.0205 / 0.0115 |

(the best clipped TAA: checker 0.080, 0.058 / 0.064; fbm 0.022, 0.0162 / 0.0177). Keeping less lets a change in
faster and costs held-still noise on the checker, where the bound fires at its cells' edges; a fraction tied to
the evidence (keep = 1 - a, or its square) did no better than a constant. The default keeps 0.25: fbm's last
frame below the TAA's, the checker held still within 7 % of keeping all; the rows ``amortized_keep_1`` and
``amortized_keep_0`` keep the ends in each run.

Results: benchmarks/results/supersample.json and supersample.png (``--shader fbm``: *_fbm.*).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch import Camera, FrameStream, ReprojectionCache, ReprojectSettings
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.camera import halton_jitter
from tctorch.techniques.supersample import AmortizedSupersampler, SupersampleSettings
from tctorch.techniques.taa import TAASettings, TemporalAA
from tctorch.utils.metrics import psnr, rmse, ssim, temporal_flicker
from tctorch.utils.shading import checker, fbm

CHECKER_FREQUENCY = 3.0  # cells per world unit on object coordinates: 2-6 px cells at 160x120 in 'orbit'
WARMUP_FRAMES = 8  # frames before the histories have settled (two full 4-frame jitter cycles)
TAA_ALPHA = 0.1  # jittered-reprojection baseline weight (the usual TAA range 0.04-0.1)
GT_FACTOR = 8  # ground truth: 8 x 8 samples per pixel
SS_FACTOR = 4  # the brute-force baseline: 4 x 4 samples per pixel
AMORTIZED_VARIANTS = {  # name -> SupersampleSettings keywords (defaults first)
    "amortized": {},
    "amortized_tau_b_0.01": dict(blur_tolerance=0.01),
    "amortized_tau_b_0.02": dict(blur_tolerance=0.02),
    "amortized_tau_b_0.05": dict(blur_tolerance=0.05),  # the default before this sweep
    "amortized_tau_b_0.2": dict(blur_tolerance=0.2),
    "amortized_alpha_0.5": dict(alpha=0.5),
    "amortized_no_history": dict(alpha=1.0, blur_tolerance=None, signal_tolerance=None),
    "amortized_no_bounds": dict(blur_tolerance=None, signal_tolerance=None),
    "amortized_2x2_grid": dict(quadrant_jitter=0.0),
    "amortized_jitter_0.5": dict(quadrant_jitter=0.5),  # half-quadrant jitter: between the grid and the default
    "amortized_2x2_grid_alpha_0.5": dict(quadrant_jitter=0.0, alpha=0.5),
    "amortized_alpha_0.2": dict(alpha=0.2),
    "amortized_dilation": dict(dilate=True),  # FSR 2-style depth dilation at background pixels
    # the signal bound's defaults before the restart: no restart, tau_eps 0.1, radius 1 (lighting_step)
    "amortized_no_restart": dict(signal_restart=False, signal_tolerance=0.1, signal_radius=1),
    "amortized_keep_1": dict(signal_restart_keep=1.0),  # the restart's ends: the bound's own lerp kept
    "amortized_keep_0": dict(signal_restart_keep=0.0),  # a detected change restarts at the new sample
}
TAA_ALPHAS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7)  # TAA's current-sample weights swept (1 would be no AA)
TAA_CLIPS = (("variance", 1.0), ("variance", 1.5), ("minmax", None))  # (clip, gamma of the variance box)
TAA_VARIANTS = {  # name -> TAASettings keywords: alpha x clip, tuned fairly (the best row is compared)
    f"taa_{clip}{'' if gamma is None else gamma}_a{alpha}":
        dict(alpha=alpha, clip=clip, **({} if gamma is None else dict(gamma=gamma)))
    for alpha in TAA_ALPHAS for clip, gamma in TAA_CLIPS
}
TAA_VARIANTS["taa_variance1.0_a0.1_core_tests"] = dict(alpha=0.1, reproject=ReprojectSettings())  # + the cache's tests
TAA_QUICK = ("taa_variance1.0_a0.1", "taa_minmax_a0.1", "taa_variance1.0_a0.1_core_tests")  # the --quick subset
LIGHT_STEP = 0.8  # lighting_step: the shading's scale from the middle frame on (a light dimmed by 20 %)
STEP_WINDOW = 15  # lighting_step: frames after the step averaged
CELL_BINS = (0.5, 1.0, 2.0, 4.0)  # px per checker cell: <0.5 is below the 2x2 grid's Nyquist limit (period < 1 px)
CELL_BIN_NAMES = ("<0.5", "0.5-1", "1-2", "2-4", ">4 or background")
# the static-view check; the settings that beat the defaults in motion are held still too (a default must hold both)
STATIC_METHODS = ("no_aa", "ss4x4", "amortized", "amortized_dilation", "amortized_2x2_grid", "amortized_alpha_0.5",
                  "amortized_jitter_0.5", "amortized_2x2_grid_alpha_0.5", "amortized_alpha_0.2", "amortized_no_restart",
                  "amortized_keep_1", "amortized_keep_0")


def cell_size_px(gb) -> torch.Tensor:
    """``(H, W)`` checker cell size in pixels at each pixel centre (background: +inf).

    The cell is ``1 / CHECKER_FREQUENCY`` object units; the pixel footprint is the larger
    object-coordinate step to the right / downward neighbour (the last row/column repeat theirs).
    """
    oc = gb.object_coordinates
    pad = torch.nn.functional.pad
    dx = pad((oc[..., :, 1:] - oc[..., :, :-1]).norm(dim=1, keepdim=True), (0, 1, 0, 0), mode="replicate")
    dy = pad((oc[..., 1:, :] - oc[..., :-1, :]).norm(dim=1, keepdim=True), (0, 0, 0, 1), mode="replicate")
    step = torch.maximum(dx, dy)[0, 0]
    cell = 1.0 / (CHECKER_FREQUENCY * step.clamp_min(1e-12))  # 1e-12: a zero step is an infinitely large cell
    return torch.where(gb.hit[0, 0], cell, float("inf"))


def binned_rmse(seq: torch.Tensor, ref: torch.Tensor, bins: torch.Tensor) -> dict:
    """RMSE and share of the squared error per cell-size bin (``bins``: (T, H, W) bin index)."""
    e2 = ((seq - ref) ** 2).mean(1)
    out = {}
    tot = float(e2.sum())
    for i, name in enumerate(CELL_BIN_NAMES):
        m = bins == i
        n = int(m.sum())
        out[name] = dict(pixel_share=n / bins.numel(), rmse=float(e2[m].mean().sqrt()) if n else None,
                         error_share=float(e2[m].sum()) / tot if tot > 0 else 0.0)
    return out


def scaled_camera(cam: Camera, factor: int) -> Camera:
    """The camera rendering ``factor`` x the resolution (same view): its pixel (a, b) block is pixel (i, j)."""
    k = cam.intrinsics.clone()
    k[:, :2] *= factor
    return Camera.from_matrices(k, cam.view_from_world, cam.width * factor, cam.height * factor)


SHADER = "checker"  # set by --shader: "checker" (hard edges) or "fbm" (smooth detail, see FBM_OCTAVES)
FBM_OCTAVES = 3  # the fbm shader's finest lattice is 3 * 2^2 = 12 cells/unit: ~0.8 px at the median footprint
#                 (0.1 unit/px), resolvable by the 2x2 cache


def shade(gb):
    """The shader on object coordinates, 0 at background: ``(B, 3, H, W)``.

    ``checker`` (default): tctorch.utils.shading.checker at ``CHECKER_FREQUENCY`` (hard edges, the
    worst case for a blur-bounded cache). ``fbm``: value-noise fbm of ``FBM_OCTAVES`` octaves at the
    same base frequency, times the checker's two-tone contrast (detail the 2x2 cache can represent,
    closer to the procedural shaders Yang et al. evaluate).
    """
    if SHADER == "fbm":
        v = fbm(gb.object_coordinates, octaves=FBM_OCTAVES, frequency=CHECKER_FREQUENCY)
        return torch.where(gb.hit, v.expand(-1, 3, -1, -1), 0.0)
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

    t0 = time.process_time()
    gts = [box_down(shade(renderer.render(scaled_camera(cam(k), GT_FACTOR), scene.time(k))), GT_FACTOR)
           for k in range(frames)]
    gt_seconds = time.process_time() - t0
    edges = torch.tensor(CELL_BINS)
    cells = torch.stack([cell_size_px(renderer.render(cam(k), scene.time(k))) for k in range(frames)])
    bins = torch.bucketize(cells, edges, right=True)
    motion_px = [renderer.render(cam(k), scene.time(k), prev=(cam(k - 1), scene.time(k - 1))) for k in (0, frames // 2)]
    motion_px = torch.cat([g.motion.norm(dim=1)[g.hit[:, 0]] for g in motion_px]).double()
    scene_stats = dict(
        cell_px_quantiles={f"q{int(q * 100)}": float(v) for q, v in zip(
            (0.05, 0.25, 0.5, 0.75, 0.95),
            torch.quantile(cells[torch.isfinite(cells)].double(),
                           torch.tensor([0.05, 0.25, 0.5, 0.75, 0.95], dtype=torch.float64)))},
        motion_px_per_frame_quantiles={f"q{int(q * 100)}": float(v) for q, v in zip(
            (0.05, 0.5, 0.95), torch.quantile(motion_px, torch.tensor([0.05, 0.5, 0.95], dtype=torch.float64)))})

    def ss4(k):
        return box_down(shade(renderer.render(scaled_camera(cam(k), SS_FACTOR), scene.time(k))), SS_FACTOR)

    methods = {
        "no_aa": dict(calls=1, make=lambda: None, step=lambda st, k: (shade(render(k)), 0.0)),
        "ss4x4": dict(calls=SS_FACTOR ** 2, make=lambda: None, step=lambda st, k: (ss4(k), 0.0)),
    }

    def taa_step(st, k):
        cache, stream = st
        gb = render(k, halton_jitter(k))
        s = shade(gb)
        f0 = time.process_time()
        out = cache.update(stream.next(gb), s).clone()
        return out, time.process_time() - f0

    methods["jittered_reprojection"] = dict(
        calls=1,
        make=lambda: (ReprojectionCache(accumulate=AccumulateSettings(alpha=TAA_ALPHA, moments=False)), FrameStream()),
        step=taa_step)

    def amortized_step(state, k):
        ss, stream = state
        gb = render(k, ss.next_jitter())
        s = shade(gb)
        frame = stream.next(gb)
        f0 = time.process_time()
        out = ss.update(frame, s)
        return out, time.process_time() - f0

    taa_variants = {n: TAA_VARIANTS[n] for n in TAA_QUICK} if args.quick else TAA_VARIANTS
    for name, kw in taa_variants.items():  # the same step as the supersampler: render with next_jitter()
        methods[name] = dict(calls=1, settings=kw, make=(lambda kw=kw: (TemporalAA(TAASettings(**kw)), FrameStream())),
                             step=amortized_step)

    variants = AMORTIZED_VARIANTS
    if args.quick:
        variants = {n: AMORTIZED_VARIANTS[n] for n in ("amortized", "amortized_tau_b_0.01", "amortized_dilation")}
    for name, kw in variants.items():
        methods[name] = dict(calls=1, settings=kw,
                             make=(lambda kw=kw: (AmortizedSupersampler(SupersampleSettings(**kw)), FrameStream())),
                             step=amortized_step)

    results = {}
    images = {}
    for name, m in methods.items():
        state = m["make"]()
        outs, secs, filt = [], [], []
        for k in range(frames):
            t1 = time.process_time()
            out, f = m["step"](state, k)
            secs.append(time.process_time() - t1)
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
            "settings": {k: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v)
                         for k, v in (m.get("settings") or {}).items()} if m.get("settings") is not None else None,
            "rmse": float(e[late].mean()), "rmse_all_frames": float(e.mean()),
            "psnr_db": float(p[late].mean()), "ssim": float(sm[late].mean()),
            "flicker_beyond_reference": float(temporal_flicker(seq[late], reference=ref[late])),
            "rmse_by_cell_px": binned_rmse(seq[late], ref[late], bins[late]),
            "rmse_per_frame": e.tolist(),
            "seconds_per_frame": statistics.median(secs),
            "filter_seconds_per_frame": statistics.median(filt),
        }
        images[name] = seq[-1]
        print(f"{name:24s} rmse {results[name]['rmse']:.4f}  psnr {results[name]['psnr_db']:.2f} dB  "
              f"ssim {results[name]['ssim']:.3f}  calls/px {m['calls']:2d}  "
              f"{results[name]['seconds_per_frame'] * 1e3:7.1f} ms/frame "
              f"(filter {results[name]['filter_seconds_per_frame'] * 1e3:.1f})",
              flush=True)
    images["ground_truth"] = gts[-1][0]
    taa_names = [n for n in results if n.startswith("taa_")]
    best_taa = min(taa_names, key=lambda n: results[n]["rmse"])
    static = static_view(renderer, scene, w, h, frames, methods, extra=(best_taa,))
    step = lighting_step(renderer, scene, w, h, frames, methods,
                         tuple(n for n in ("amortized", "amortized_no_restart", "amortized_keep_1",
                                               "amortized_keep_0", best_taa) if n in methods))
    a, s4 = results["amortized"], results["ss4x4"]
    summary = {
        "amortized_over_ss4x4_rmse": a["rmse"] / s4["rmse"],
        "amortized_over_ss4x4_shading_cost": a["shader_calls_per_pixel"] / s4["shader_calls_per_pixel"],
        "amortized_over_ss4x4_seconds": a["seconds_per_frame"] / s4["seconds_per_frame"],
        "amortized_over_no_aa_rmse": a["rmse"] / results["no_aa"]["rmse"],
        "amortized_over_jittered_reprojection_rmse": a["rmse"] / results["jittered_reprojection"]["rmse"],
        "best_taa_in_motion": best_taa,
        "amortized_over_best_taa_rmse": a["rmse"] / results[best_taa]["rmse"],
        "amortized_over_best_taa_rmse_held_still": static["amortized"] / static[best_taa],
        # the default must be the best setting measured in motion and held still, or the trade named
        "best_amortized_in_motion": min((n for n in results if n.startswith("amortized")),
                                        key=lambda n: results[n]["rmse"]),
        "best_amortized_held_still": min((n for n in static if n.startswith("amortized")), key=static.get),
        "target_met": bool(a["rmse"] < s4["rmse"] and a["shader_calls_per_pixel"] <= s4["shader_calls_per_pixel"] / 5),
    }
    return dict(config=dict(width=w, height=h, frames=frames, scene="orbit", checker_frequency=CHECKER_FREQUENCY,
                            warmup_frames=WARMUP_FRAMES, gt_samples=GT_FACTOR ** 2, gt_seconds=gt_seconds,
                            quick=args.quick, cell_bins_px=CELL_BINS),
                scene_stats=scene_stats, methods=results, summary=summary, static_view=static, lighting_step=step,
                machine=machine_info()), images


def static_view(renderer, scene, w, h, frames, methods, extra=()) -> dict:
    """Frame 0 of ``orbit`` held still (camera and objects) for ``frames`` frames: does history converge?

    Per method: RMSE vs the 64 spp ground truth at the last frame; ``raw_mean`` is the plain mean
    of the same jittered one-sample renders the amortized method shades (its ideal on a static view).
    """
    cam0 = scene.camera(0, w, h, (0.0, 0.0))
    t0 = scene.time(0)
    gt = box_down(shade(renderer.render(scaled_camera(cam0, GT_FACTOR), t0)), GT_FACTOR)
    out = {"no_aa": float(rmse(shade(renderer.render(cam0, t0)), gt)),
           "ss4x4": float(rmse(box_down(shade(renderer.render(scaled_camera(cam0, SS_FACTOR), t0)), SS_FACTOR), gt))}
    raw = 0.0
    for name in (n for n in (*STATIC_METHODS[2:], *extra) if n in methods):  # (--quick runs fewer)
        ss, stream = methods[name]["make"]()
        for _ in range(frames):
            jit = ss.next_jitter()
            gb = renderer.render(scene.camera(0, w, h, jit), t0, prev=(cam0, t0))
            s = shade(gb)
            img = ss.update(stream.next(gb), s)
            if name == "amortized":
                raw = raw + s
        out[name] = float(rmse(img, gt))
    out["raw_mean_of_amortized_samples"] = float(rmse(raw / frames, gt))
    print("static view:", {k: round(v, 4) for k, v in out.items()}, flush=True)
    return out


def lighting_step(renderer, scene, w, h, frames, methods, names) -> dict:
    """Frame 0 of ``orbit`` held still, its shading scaled by ``LIGHT_STEP`` from the middle frame on (a light
    dimmed): how fast does each history follow a change of the signal itself (no motion to flag it)?

    Per method: RMSE against the 64 spp ground truth scaled alike, the frame before the step, its mean over the
    ``STEP_WINDOW`` frames after it, and at the last frame; ``per_frame`` every frame's RMSE.
    """
    cam0 = scene.camera(0, w, h, (0.0, 0.0))
    t0 = scene.time(0)
    gt = box_down(shade(renderer.render(scaled_camera(cam0, GT_FACTOR), t0)), GT_FACTOR)
    at = frames // 2
    out = {"scale": LIGHT_STEP, "step_frame": at, "window": STEP_WINDOW}
    for name in names:
        ss, stream = methods[name]["make"]()
        errs = []
        for f in range(frames):
            gb = renderer.render(scene.camera(0, w, h, ss.next_jitter()), t0, prev=(cam0, t0))
            k = LIGHT_STEP if f >= at else 1.0
            errs.append(float(rmse(ss.update(stream.next(gb), shade(gb) * k), gt * k)))
        window = errs[at + 1:at + 1 + STEP_WINDOW]
        out[name] = {"before": errs[at - 1], "after_mean": sum(window) / max(len(window), 1),
                     "last": errs[-1], "per_frame": errs}
    print("lighting step:", {n: {k: round(v, 4) for k, v in out[n].items() if k != "per_frame"} for n in names},
          flush=True)
    return out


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
    ap.add_argument("--shader", choices=("checker", "fbm"), default="checker",
                    help="checker: the default row (hard edges); fbm: smooth multi-scale detail (second row)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared 2-core box two threads wait on each other)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    d = (96, 72, 16) if args.quick else (160, 120, 60)
    args.width = args.width or d[0]
    args.height = args.height or d[1]
    args.frames = args.frames or d[2]
    global SHADER
    SHADER = args.shader
    result, images = run(args)
    result["config"]["shader"] = args.shader
    name = (("supersample_quick" if args.quick else "supersample")
            + ("" if args.shader == "checker" else "_" + args.shader)
            + ("" if (args.width, args.height) == d[:2] else f"_{args.width}x{args.height}"))
    write_result(name, result)
    plot(result, images, figure_path(name))
    print(result["summary"])


if __name__ == "__main__":
    main()
