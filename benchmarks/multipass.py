"""Multi-pass effects through the reprojection cache vs brute force: time against error.

Run:  .venv/bin/python -m benchmarks.multipass [--quick] [--width W --height H] [--octaves N]

Scene ``orbit`` (moving objects, orbiting camera), Embree G-buffers, the expensive shader of
:mod:`tctorch.utils.shading` (fbm with ``--octaves`` octaves x (ambient + Lambert) + Blinn-Phong).
Shading is timed apart from the G-buffers the renderer makes for every sub-view (both methods
need them; the cached one needs the source view's too).

* Stereo: right-eye cost through the cache (fetch + reshade misses; ``split`` also recomputes
  the highlight everywhere) over brute force (shade the right eye), and PSNR of the cached right
  eye vs the brute-force one (foreground pixels), for several baselines. Target: <= 0.35x at
  >= 40 dB in ``split`` mode.
* Motion blur with 3, 6, 14 time samples (shade the middle of the shutter, reproject), depth of
  field with 4, 9, 20 aperture samples (shade the lens centre, reproject); error = PSNR vs a
  64-sample brute-force reference. Target (the seed's slides): at equal time per frame the
  cached version affords at least twice the samples of brute force, at no worse error.
* Overheads: the cached path with a free shader (reprojection + bookkeeping only) and a plain
  copy of the same view's G-buffer bytes.

Timings: process CPU seconds (the work done, the fairer measure on a machine shared with other
jobs; one torch thread by default), warm-up, then rounds that run brute force and the cached
method back to back (:func:`benchmarks.common.time_interleaved`); medians, and the median of
per-round ratios. Absolute times are still noisy; compare ratios.
Results: benchmarks/results/multipass.json and multipass.png (``--quick``: multipass_quick.*).
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from benchmarks.common import figure_path, machine_info, median_ratio, time_interleaved, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch.techniques.multipass import (
    MultipassSettings,
    brute_force,
    depth_of_field,
    lens_cameras,
    motion_blur,
    reuse_view,
    shade_view,
    shutter_times,
    stereo_camera,
)
from tctorch.utils.metrics import psnr
from tctorch.utils.shading import ExpensiveShader

TIME = 2.0  # scene time of the frame, seconds
SHUTTER = 0.8  # seconds: up to ~25 px of camera + object motion at 320x180
APERTURE_RADIUS = 0.4  # world units (the scene is ~10 units across): circles of confusion up to ~15 px
SHADERS = {  # the same 12-octave cost; "band-limited" keeps its finest octave near the pixel scale
    "default": {},  # tctorch.utils.shading defaults: octaves up to 2 * 2^11 cells/unit, far past Nyquist
    "band-limited": {"lacunarity": 1.5, "frequency": 0.25},  # finest octave 0.25 * 1.5^11 = 22 cells/unit
}
REFERENCE_SAMPLES = 64  # brute-force samples of the reference image
REFERENCE_CHUNKS = 4  # the reference is shaded 16 views at a time (peak memory of one shader call)
STEREO_BASELINES = (0.05, 0.1, 0.25, 0.5)  # world units
MB_SAMPLES = (3, 6, 14)  # the seed's counts (60 fps: 3 vs 6, 30 fps: 6 vs 14)
DOF_SAMPLES = (4, 9, 20)  # the seed's counts (45 fps: 4 vs 9, 20 fps: 9 vs 20)
SEED_PAIRS = {"motion_blur": ((3, 6), (6, 14)), "depth_of_field": ((4, 9), (9, 20))}


def free_shader(rows, pixels):
    """A shader that costs nothing: what remains is reprojection and bookkeeping."""
    return rows["albedo"]


def render_timed(renderer, cams, times_s, prev):
    """G-buffers of (camera, time) pairs with motion into ``prev``; returns (list, CPU seconds)."""
    t0 = time.process_time()
    out = [renderer.render(c, t, prev=prev) for c, t in zip(cams, times_s)]
    return out, time.process_time() - t0


def db(x) -> float:
    v = float(x)
    return v if math.isfinite(v) else 200.0  # equal images: report a finite ceiling


# ------------------------------------------------------------------------------------- stereo
def bench_stereo(renderer, scene, shader, w, h, rounds, baselines=STEREO_BASELINES):
    left = scene.camera_path.camera(TIME, w, h)
    (gl,), t_gbuffer = render_timed(renderer, [left], [TIME], (left, TIME))
    rows = []
    for baseline in baselines:
        right = stereo_camera(left, baseline)
        gr = renderer.render(right, TIME, prev=(left, TIME))
        brute = shade_view(shader, gr, right)
        caches = {"full": shade_view(shader, gl, left), "split": shade_view(shader.view_independent, gl, left)}
        settings = {m: MultipassSettings(mode=m) for m in ("full", "split")}
        fns = {"brute_force": lambda: shade_view(shader, gr, right)}
        for m in ("full", "split"):
            fns[m] = (lambda m=m: reuse_view(shader, gr, right, gl, left, caches[m], settings[m]))
        fns["free_shader"] = lambda: reuse_view(free_shader, gr, right, gl, left, caches["full"],
                                                MultipassSettings(layers=("albedo",)))
        layers = [v for _, v in gr.items()]
        fns["copy_gbuffer"] = lambda: [v.clone() for v in layers]
        tm = time_interleaved(fns, rounds)
        row = {"baseline": baseline, "brute_force_s": tm["brute_force"]["cpu_median_s"],
               "reprojection_only_s": tm["free_shader"]["cpu_median_s"],
               "copy_gbuffer_s": tm["copy_gbuffer"]["cpu_median_s"]}
        imgs = {}
        for m in ("full", "split"):
            r = reuse_view(shader, gr, right, gl, left, caches[m], settings[m])
            imgs[m] = r.image
            fg = int(gr.hit.sum())
            row[m] = {"right_eye_s": tm[m]["cpu_median_s"], "cost_ratio": median_ratio(tm, m, "brute_force"),
                      "psnr_db": db(psnr(r.image, brute, mask=gr.hit, data_range=1.0)),
                      "hit_rate": float(r.valid.sum()) / fg, "reshaded_pixels": int(r.reshaded.sum())}
        # what full mode gets wrong on its own: the left eye's highlights (full vs split differ only there)
        row["view_dependent_error_psnr_db"] = db(psnr(imgs["full"], imgs["split"], mask=gr.hit, data_range=1.0))
        rows.append(row)
        print(f"stereo b={baseline:<5} brute {row['brute_force_s'] * 1e3:6.1f} ms | "
              + " | ".join(f"{m} {row[m]['cost_ratio']:.3f}x {row[m]['psnr_db']:.1f} dB hit {row[m]['hit_rate']:.3f}"
                           for m in ("full", "split")))
    return {"gbuffer_per_view_s": t_gbuffer, "baselines": rows}


# ------------------------------------------------------------------------- motion blur, DoF
def bench_blend(effect, renderer, scene, shader, w, h, counts, rounds):
    """Brute force and cached for each sample count; error vs the 64-sample brute-force reference."""
    mid_cam = scene.camera_path.camera(TIME, w, h)
    if effect == "motion_blur":
        def views(n):
            ts = shutter_times(n, TIME, SHUTTER)
            return [scene.camera_path.camera(t, w, h) for t in ts], ts
        run_cached = motion_blur
    else:
        # in focus at the point the camera looks at (its view depth is its distance)
        focus = float(torch.linalg.norm(mid_cam.position[0] - torch.from_numpy(scene.camera_path.target_at(TIME))))

        def views(n):
            return lens_cameras(mid_cam, n, APERTURE_RADIUS, focus), [TIME] * n
        run_cached = depth_of_field
    prev = (mid_cam, TIME)
    (mid,), t_source_gbuffer = render_timed(renderer, [mid_cam], [TIME], prev)
    rc, rt = views(REFERENCE_SAMPLES)
    # in REFERENCE_CHUNKS equal chunks (memory: one shader call per chunk), averaged with equal weights
    parts = []
    for c in range(REFERENCE_CHUNKS):
        sl = slice(c * REFERENCE_SAMPLES // REFERENCE_CHUNKS, (c + 1) * REFERENCE_SAMPLES // REFERENCE_CHUNKS)
        ref_views, _ = render_timed(renderer, rc[sl], rt[sl], prev)
        parts.append(brute_force(shader, ref_views, rc[sl]).image)
    reference = torch.stack(parts).mean(0)
    del ref_views, parts
    rows = []
    for n in counts:
        cams, ts = views(n)
        samples, t_gb = render_timed(renderer, cams, ts, prev)
        fns = {"brute_force": lambda: brute_force(shader, samples, cams)}
        settings = {m: MultipassSettings(mode=m) for m in ("full", "split")}
        for m in ("full", "split"):
            fns[m] = (lambda m=m: run_cached(shader, mid, mid_cam, samples, cams, settings[m]))
        tm = time_interleaved(fns, rounds)
        bf = brute_force(shader, samples, cams)
        row = {"samples": n, "gbuffer_s": t_gb, "source_gbuffer_s": t_source_gbuffer,
               "max_motion_px": max(float(g.motion.abs().amax()) for g in samples),
               "brute_force": {"shading_s": tm["brute_force"]["cpu_median_s"],
                               "psnr_db": db(psnr(bf.image, reference, data_range=1.0)),
                               "shaded_pixels": bf.shaded_pixels}}
        for m in ("full", "split"):
            r = run_cached(shader, mid, mid_cam, samples, cams, settings[m])
            row[m] = {"shading_s": tm[m]["cpu_median_s"], "cost_ratio": median_ratio(tm, m, "brute_force"),
                      "psnr_db": db(psnr(r.image, reference, data_range=1.0)),
                      "psnr_vs_brute_same_n_db": db(psnr(r.image, bf.image, data_range=1.0)),
                      "hit_rate": r.hit_rate, "shaded_pixels": r.shaded_pixels}
        rows.append(row)
        print(f"{effect} n={n:<3} gbuf {t_gb * 1e3:7.1f} ms | brute {row['brute_force']['shading_s'] * 1e3:7.1f} ms "
              f"{row['brute_force']['psnr_db']:.1f} dB | "
              + " | ".join(f"{m} {row[m]['shading_s'] * 1e3:7.1f} ms {row[m]['psnr_db']:.1f} dB "
                           f"hit {row[m]['hit_rate']:.3f}"
                           for m in ("full", "split")))
    return {"reference_samples": REFERENCE_SAMPLES, "rows": rows}


def seed_claims(effect: str, res: dict) -> list[dict]:
    """The slides' pairs: does the cached run with about twice the samples cost no more and err no more?"""
    by_n = {r["samples"]: r for r in res["rows"]}
    out = []
    for nb, nc in SEED_PAIRS[effect]:
        if nb not in by_n or nc not in by_n:
            continue
        b = by_n[nb]["brute_force"]
        bt = b["shading_s"] + by_n[nb]["gbuffer_s"]
        for mode in ("full", "split"):
            c = by_n[nc][mode]
            ct = c["shading_s"] + by_n[nc]["gbuffer_s"] + by_n[nc]["source_gbuffer_s"]
            out.append({"brute_samples": nb, "cached_samples": nc, "mode": mode,
                        "brute_shading_s": b["shading_s"], "cached_shading_s": c["shading_s"],
                        "brute_total_s": bt, "cached_total_s": ct,
                        "brute_psnr_db": b["psnr_db"], "cached_psnr_db": c["psnr_db"],
                        "holds_shading": c["shading_s"] <= b["shading_s"] and c["psnr_db"] >= b["psnr_db"],
                        "holds_with_gbuffers": ct <= bt and c["psnr_db"] >= b["psnr_db"]})
    return out


# ----------------------------------------------------------------------------------------- plot
def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    configs = list(result["shaders"])
    fig, axes = plt.subplots(len(configs), 3, figsize=(16, 4.6 * len(configs)), squeeze=False)
    for row_axes, cfg in zip(axes, configs):
        res = result["shaders"][cfg]
        ax = row_axes[0]
        rows = res["stereo"]["baselines"]
        for m, mk in (("full", "o-"), ("split", "s-")):
            ax.plot([r[m]["cost_ratio"] for r in rows], [r[m]["psnr_db"] for r in rows], mk, label=f"cached ({m})")
            for r in rows:
                ax.annotate(f"b={r['baseline']}", (r[m]["cost_ratio"], r[m]["psnr_db"]), fontsize=7)
        ax.axvline(0.35, color="grey", ls=":", lw=1)
        ax.axhline(40.0, color="grey", ls=":", lw=1)
        ax.set_xlabel("right-eye cost / brute force (target <= 0.35)")
        ax.set_ylabel("PSNR vs brute-force right eye (dB)")
        ax.set_title(f"[{cfg} shader] stereo")
        ax.legend(fontsize=8)
        for ax, effect in ((row_axes[1], "motion_blur"), (row_axes[2], "depth_of_field")):
            rows = res[effect]["rows"]
            for key, mk, lab in (("brute_force", "k^-", "brute force"), ("full", "o-", "cached (full)"),
                                 ("split", "s-", "cached (split)")):
                xs = [r[key]["shading_s"] * 1e3 for r in rows]
                ys = [r[key]["psnr_db"] for r in rows]
                ax.plot(xs, ys, mk, label=lab)
                for r, x, y in zip(rows, xs, ys):
                    ax.annotate(str(r["samples"]), (x, y), fontsize=7, xytext=(3, -8), textcoords="offset points")
            gx = [(r["brute_force"]["shading_s"] + r["gbuffer_s"]) * 1e3 for r in rows]
            ax.plot(gx, [r["brute_force"]["psnr_db"] for r in rows], "k:", lw=1, label="brute force + G-buffers")
            gx = [(r["split"]["shading_s"] + r["gbuffer_s"] + r["source_gbuffer_s"]) * 1e3 for r in rows]
            ax.plot(gx, [r["split"]["psnr_db"] for r in rows], "C1:", lw=1, label="cached (split) + G-buffers")
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel("time per frame (ms, log): shading (solid), + G-buffers (dotted)")
            ax.set_ylabel(f"PSNR vs {REFERENCE_SAMPLES}-sample brute force (dB)")
            ax.set_title(f"[{cfg} shader] " + effect.replace("_", " ") + " (labels: samples)")
            ax.legend(fontsize=7)
    m = result["machine"]
    fig.suptitle(f"{result['width']}x{result['height']}, fbm {result['octaves']} octaves, "
                 f"{m['torch_threads']} torch thread(s), load {m['load_average']} (shared machine: timings noisy)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small images, one shader, fewer counts and rounds (< 60 s)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--octaves", type=int, default=12)
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: OpenMP spin-waiting ruins 2-thread timings on a loaded box)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    w = a.width or (128 if a.quick else 320)
    h = a.height or (72 if a.quick else 180)
    rounds = a.rounds or (1 if a.quick else 5)
    baselines = (0.1, 0.25) if a.quick else STEREO_BASELINES
    mb = MB_SAMPLES[:2] if a.quick else MB_SAMPLES
    dof = DOF_SAMPLES[:2] if a.quick else DOF_SAMPLES
    configs = ["band-limited"] if a.quick else list(SHADERS)
    scene = get_scene("orbit")
    renderer = Renderer(scene, threads=2)
    result = {"width": w, "height": h, "octaves": a.octaves, "rounds": rounds, "quick": a.quick,
              "time": TIME, "shutter_s": SHUTTER, "aperture_radius": APERTURE_RADIUS,
              "machine": machine_info(), "shaders": {}}
    for cfg in configs:
        shader = ExpensiveShader(octaves=a.octaves, **SHADERS[cfg])
        print(f"--- {cfg} shader: {shader.settings}")
        res = {"settings": {k: getattr(shader.settings, k) for k in ("octaves", "lacunarity", "gain", "frequency")}}
        res["stereo"] = bench_stereo(renderer, scene, shader, w, h, rounds, baselines)
        res["motion_blur"] = bench_blend("motion_blur", renderer, scene, shader, w, h, mb, rounds)
        res["depth_of_field"] = bench_blend("depth_of_field", renderer, scene, shader, w, h, dof, rounds)
        res["claims"] = {e: seed_claims(e, res[e]) for e in SEED_PAIRS}
        for e, cs in res["claims"].items():
            for c in cs:
                print(f"{e} [{c['mode']}]: brute {c['brute_samples']} ({c['brute_shading_s'] * 1e3:.0f} ms, "
                      f"{c['brute_psnr_db']:.1f} dB) vs cached {c['cached_samples']} "
                      f"({c['cached_shading_s'] * 1e3:.0f} ms, "
                      f"{c['cached_psnr_db']:.1f} dB): holds (shading) {c['holds_shading']}, "
                      f"with G-buffers {c['holds_with_gbuffers']}")
        result["shaders"][cfg] = res
    result["machine_after"] = machine_info()
    name = "multipass_quick" if a.quick else "multipass"  # a quick run never overwrites the full results
    write_result(name, result)
    plot(result, figure_path(name))
    return result


if __name__ == "__main__":
    main()
