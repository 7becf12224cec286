"""Imperfect shadow maps (Ritschel et al. 2008) and temporally coherent ISM (Knecht et al.) against ray-traced truth.

    .venv/bin/python -m benchmarks.ism --jobs 3   # cornell_light, cornell, orbit; 320x240; 60 frames
    .venv/bin/python -m benchmarks.ism --jobs 3 --sizes 640x360 --name ism_640x360
    .venv/bin/python -m benchmarks.ism --quick    # cornell_light, cornell; 96x72; 20 frames (~1-2 min)

Writes ``benchmarks/results/ism[_quick].json`` and ``.png``.

Scenes: ``cornell_light`` (the Cornell box, its area light moving, nothing else but the camera),
``cornell`` (its short block moving) and ``orbit`` (a sun and an area light, objects moving, the
camera orbiting). Per scene and resolution, the frames ``0 .. frames - 1`` of the scene's path with
analytic motion; per VPL count ``N`` one VPL stream (``data_gen.vpl.VPLSampler``, seed 0) and one
point set (``SurfaceSampler``, 64 k points), both methods fed the same VPLs and the same atlas:

* ``ism N``: :func:`tctorch.techniques.ism.indirect` with the ISM atlas (32^2 maps, pull-push);
* ``temporal N``: ``TemporalISM`` (default weights) over the ``ism N`` estimate of each frame;
* ``exact N``: the same VPLs with exact Embree visibility (``data_gen.reference.vpl_indirect``):
  reference (a);
* ``ism kept 64``: ISM with 64 VPLs kept for the whole sequence (no re-sampling), the flicker of a
  plain ISM whose VPLs only move with the light (when 64 is among ``--vpls``).

The VPL stream re-samples ``--resample`` of the slots per frame (default 1: a fresh set every frame,
so the temporal method's history gathers new VPLs every frame, as in Knecht et al.); ISM at equal
VPLs sees the very same sets.

Errors on evaluation frames (every ``eval_every``-th frame): RMSE (per channel, W/m^2) over the hit
pixels of a regular subset (every ``pixel_stride``-th pixel in x and y; the references are ray
traced there only) against (a) and against (b), ``data_gen.reference.path_traced_indirect``
(``ref_samples`` rays per pixel). The 1024-VPL runs are too costly for every frame here: ``ism 1024``
and ``exact 1024`` run on every ``eval_every_1024``-th frame only (ISM has no history, so its
errors there are exact; it has no flicker figure); the target "temporal 256 <= ISM 1024" compares
both on those frames (``rmse_b_per_frame``). After-glow: on each evaluation frame ``k >= 5``,
the pixels whose reference (b) luminance changed by more than 10% between frames ``k - 5`` and ``k``
(the change over the last 5 frames, sampled at its ends), the RMSE there against (b), temporal vs ISM.
Flicker: ``tctorch.utils.metrics.warped_flicker`` of each consecutive pair of outputs, the previous
one reprojected by the frame's taps (cache hits only), mean over the pairs.

Time per frame: process CPU time with one torch thread (the machine is shared: two torch threads
were ~40x slower per op under the load here), median over frames: ISM = atlas build + gather;
temporal = ISM + its update; exact = the reference's time on the pixel subset scaled by the ratio of
hit pixels (an extrapolation: its cost is linear in the pixel count).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from benchmarks.common import figure_path, write_result
from data_gen.raycast import Renderer
from data_gen.reference import path_traced_indirect, vpl_indirect
from data_gen.scenes import cornell_light, get_scene
from data_gen.vpl import SurfaceSampler, VPLSampler
from tctorch import GBuffer
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings, fetch
from tctorch.techniques.ism import ISMSettings, TemporalISM, TemporalISMSettings, build_ism, indirect
from tctorch.utils.metrics import rmse, warped_flicker

POINTS = 1 << 16  # scene points per scene (64 disjoint subsets of 1024)
AFTERGLOW_CHANGE = 0.10  # relative luminance change of reference (b) that marks a pixel as changed
AFTERGLOW_LAG = 5  # frames
KEPT_VPLS = 64  # VPLs of the no-re-sampling ISM run
LUMA = (0.2126, 0.7152, 0.0722)
VARIANTS = {  # TemporalISM settings tried beside the defaults on the same estimates (the weights' effect)
    "before": dict(position_weight=10.0, illumination_weight=0.5, max_confidence=0.9),  # the defaults before the sweep
    "w_p=1": dict(position_weight=1.0), "w_i=0.1": dict(illumination_weight=0.1),
    "c_B=0.85": dict(max_confidence=0.85), "c_B=0.9": dict(max_confidence=0.9),
}


def _scene(name: str):
    return cornell_light() if name == "cornell_light" else get_scene(name)


def _subset(gb: GBuffer, stride: int) -> GBuffer:
    """Every ``stride``-th pixel in x and y of the layers the references read."""
    def sl(x):
        return None if x is None else x[..., ::stride, ::stride].contiguous()
    return GBuffer(hit=sl(gb.hit), position=sl(gb.position), normal=sl(gb.normal),
                   geometric_normal=sl(gb.geometric_normal))


def _luma(x: torch.Tensor) -> torch.Tensor:
    w = torch.tensor(LUMA, dtype=x.dtype).reshape(1, 3, 1, 1)
    return (x * w).sum(1, keepdim=True)


def _cpu(fn):
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def run_scene(name: str, width: int, height: int, a: argparse.Namespace) -> dict:
    scene = _scene(name)
    r = Renderer(scene, threads=2)
    surf = SurfaceSampler(scene, POINTS, seed=0)
    frames = []
    t_render = time.perf_counter()
    for k in range(a.frames):
        def cam(j):
            return scene.camera(j, width, height)
        gb = r.render(cam(k), scene.time(k), prev=(cam(k - 1), scene.time(k - 1)))
        frames.append((cam(k), gb))
    t_render = time.perf_counter() - t_render
    eval_frames = list(range(0, a.frames, a.eval_every))
    ref_b, subs, t_ref_b = {}, {}, []
    for k in eval_frames:
        subs[k] = _subset(frames[k][1], a.pixel_stride)
        ref_b[k], dt = _cpu(lambda k=k: path_traced_indirect(r, subs[k], scene.time(k), samples=a.ref_samples))
        t_ref_b.append(dt)
    hit_ratio = float(frames[0][1].hit.sum()) / max(1.0, float(subs[0].hit.sum()))
    settings = ISMSettings()
    out = {"scene": name, "width": width, "height": height, "frames": a.frames, "eval_frames": eval_frames,
           "render_s": t_render, "ref_b_cpu_s_median": statistics.median(t_ref_b), "methods": {}}
    runs = [(n, a.resample, True) for n in a.vpls if n != 1024]
    if KEPT_VPLS in a.vpls:
        runs.append((KEPT_VPLS, 0.0, False))
    if 1024 in a.vpls:
        runs.append((1024, a.resample, None))
    for n, resample, temporal in runs:
        sampler = VPLSampler(r, n, seed=0, resample_fraction=resample)
        tism = TemporalISM()
        stream = FrameStream()
        every = a.eval_every if temporal is not None else a.eval_every_1024
        tag = f"{n}" if resample > 0 else f"kept {n}"
        variants = {f"temporal {tag} {v}": TemporalISM(**kw) for v, kw in VARIANTS.items()} if temporal else {}
        names = (f"ism {tag}", f"temporal {tag}", *variants) if temporal else (f"ism {tag}",)
        res = {m: {"rmse_a": [], "rmse_b": [], "rmse_b_frames": [], "afterglow_rmse_b": [], "flicker": [],
                   "cpu_s": []} for m in names}
        if temporal is not False:
            res[f"exact {tag}"] = {"rmse_a": [], "rmse_b": [], "rmse_b_frames": [], "afterglow_rmse_b": [],
                                   "cpu_s": []}
        prev = {}
        for k in range(a.frames):
            cam, gb = frames[k]
            t = scene.time(k)
            need = k % every == 0
            if temporal is None and not need:
                sampler.advance()
                continue
            frame = stream.next(gb, cam)
            vpls = sampler.vpls(t)
            pts = surf.points(t)
            est, dt_ism = _cpu(lambda: indirect(gb, vpls, build_ism(vpls, pts, settings)))
            outs = {f"ism {tag}": (est, dt_ism)}
            if temporal:
                sm, dt_t = _cpu(lambda: tism.update(frame, est))
                outs[f"temporal {tag}"] = (sm, dt_ism + dt_t)
                for m, tv in variants.items():
                    vs, dt_v = _cpu(lambda tv=tv: tv.update(frame, est))
                    outs[m] = (vs, dt_ism + dt_v)
            if temporal is not None and k > 0:
                taps = frame.taps(ReprojectSettings())
                for m, (img, _) in outs.items():
                    warped = fetch(prev[m], taps)
                    res[m]["flicker"].append(float(warped_flicker(torch.cat([prev[m], img]), warped, taps.valid)))
            for m, (img, dt) in outs.items():
                res[m]["cpu_s"].append(dt)
                prev[m] = img
            if need and k in ref_b and temporal is not False:
                sub = subs[k]
                ra, dt_a = _cpu(lambda: vpl_indirect(r, sub, vpls, t, min_distance=settings.min_distance))
                res[f"exact {tag}"]["cpu_s"].append(dt_a * hit_ratio)
                outs[f"exact {tag}"] = (None, 0.0)
                mask = sub.hit
                glow = None
                if k - AFTERGLOW_LAG in ref_b:
                    y0, y1 = _luma(ref_b[k - AFTERGLOW_LAG]), _luma(ref_b[k])
                    glow = mask & ((y1 - y0).abs() > AFTERGLOW_CHANGE * y1.clamp_min(1e-6))
                    if not bool(glow.any()):
                        glow = None
                for m in outs:
                    img = ra if m.startswith("exact") else outs[m][0][..., ::a.pixel_stride, ::a.pixel_stride]
                    res[m]["rmse_a"].append(float(rmse(img, ra, mask)))
                    res[m]["rmse_b"].append(float(rmse(img, ref_b[k], mask)))
                    res[m]["rmse_b_frames"].append(k)
                    if glow is not None:
                        res[m]["afterglow_rmse_b"].append(float(rmse(img, ref_b[k], glow)))
            elif need and k in ref_b:
                mask = subs[k].hit
                img = est[..., ::a.pixel_stride, ::a.pixel_stride]
                res[f"ism {tag}"]["rmse_b"].append(float(rmse(img, ref_b[k], mask)))
                res[f"ism {tag}"]["rmse_b_frames"].append(k)
            sampler.advance()
        for m, v in res.items():
            out["methods"][m] = {
                "vpls": n, "resample_fraction": resample,
                "rmse_a": statistics.mean(v["rmse_a"]) if v["rmse_a"] else None,
                "rmse_b": statistics.mean(v["rmse_b"]) if v["rmse_b"] else None,
                "afterglow_rmse_b": statistics.mean(v["afterglow_rmse_b"]) if v["afterglow_rmse_b"] else None,
                "afterglow_frames": len(v["afterglow_rmse_b"]),
                "flicker": statistics.mean(v["flicker"]) if v.get("flicker") else None,
                "cpu_s_per_frame": statistics.median(v["cpu_s"]) if v["cpu_s"] else None,
                "eval_frames": len(v["rmse_b"]),
                "rmse_b_per_frame": dict(zip(v["rmse_b_frames"], v["rmse_b"])),
            }
        print(f"  {name} {width}x{height} N={n} {tag}: " + "; ".join(
            f"{m}: b {_f(out['methods'][m]['rmse_b'])} a {_f(out['methods'][m]['rmse_a'])} "
            f"flk {_f(out['methods'][m]['flicker'])} {_f(out['methods'][m]['cpu_s_per_frame'])} s"
            for m in res), flush=True)
    out["targets"] = _targets(out["methods"], a.vpls)
    return out


def _f(x):
    return "-" if x is None else f"{x:.4g}"


def _targets(m: dict, vpls) -> dict:
    t = {}
    for n in [v for v in vpls if v != 1024]:
        ism, tem = m.get(f"ism {n}"), m.get(f"temporal {n}")
        if ism and tem:
            t[f"flicker {n}: temporal <= ism / 3"] = {
                "temporal": tem["flicker"], "ism": ism["flicker"],
                "ratio": tem["flicker"] / ism["flicker"] if ism["flicker"] else None,
                "met": tem["flicker"] <= ism["flicker"] / 3.0}
            t[f"rmse_b {n}: temporal < ism"] = {"temporal": tem["rmse_b"], "ism": ism["rmse_b"],
                                                "met": tem["rmse_b"] < ism["rmse_b"]}
            if tem["afterglow_rmse_b"] is not None and ism["afterglow_rmse_b"] is not None:
                t[f"afterglow {n}: temporal <= 2 ism"] = {
                    "temporal": tem["afterglow_rmse_b"], "ism": ism["afterglow_rmse_b"],
                    "ratio": tem["afterglow_rmse_b"] / ism["afterglow_rmse_b"],
                    "met": tem["afterglow_rmse_b"] <= 2.0 * ism["afterglow_rmse_b"]}
    if "temporal 256" in m and "ism 1024" in m:
        a, b = m["temporal 256"], m["ism 1024"]
        # on the frames both were scored on (ISM 1024 runs on every eval_every_1024-th frame only)
        frames = sorted(set(a["rmse_b_per_frame"]) & set(b["rmse_b_per_frame"]))
        ra = statistics.mean(a["rmse_b_per_frame"][k] for k in frames)
        rb = statistics.mean(b["rmse_b_per_frame"][k] for k in frames)
        t["temporal 256 vs ism 1024: rmse_b <= and cheaper"] = {
            "frames": frames, "temporal_256_rmse_b": ra, "ism_1024_rmse_b": rb,
            "temporal_256_rmse_b_all_eval_frames": a["rmse_b"],
            "temporal_256_cpu_s": a["cpu_s_per_frame"], "ism_1024_cpu_s": b["cpu_s_per_frame"],
            "met": ra <= rb and a["cpu_s_per_frame"] < b["cpu_s_per_frame"]}
    return t


def _variant(method: str) -> bool:
    return any(method.endswith(" " + v) for v in VARIANTS)


def plot(results: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, len(results), figsize=(4.2 * len(results), 7), squeeze=False)
    for j, res in enumerate(results):
        ax, bx = axes[0, j], axes[1, j]
        for m, v in res["methods"].items():
            if v["rmse_b"] is None or v["cpu_s_per_frame"] is None or _variant(m):
                continue
            kind = m.split()[0]
            ax.scatter(v["cpu_s_per_frame"], v["rmse_b"], marker={"ism": "o", "temporal": "s", "exact": "^"}[kind],
                       label=m)
        ax.set_xscale("log")
        ax.set_xlabel("CPU s / frame")
        ax.set_ylabel("RMSE vs path traced (b), W/m^2")
        ax.set_title(f"{res['scene']} {res['width']}x{res['height']}")
        ax.legend(fontsize=6)
        names = [m for m, v in res["methods"].items() if v.get("flicker") is not None and not _variant(m)]
        bx.bar(range(len(names)), [res["methods"][m]["flicker"] for m in names])
        bx.set_xticks(range(len(names)), names, rotation=45, fontsize=7, ha="right")
        bx.set_ylabel("warped flicker, W/m^2")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--scenes", default=None, help="comma list (default: the mode's)")
    p.add_argument("--sizes", default=None, help="comma list of WxH (default: the mode's)")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--vpls", default=None, help="comma list of VPL counts (default: the mode's)")
    p.add_argument("--resample", type=float, default=1.0, help="fraction of VPL slots re-drawn per frame")
    p.add_argument("--plot-only", action="store_true", help="redraw the plot of the mode's (possibly partial) JSON")
    p.add_argument("--jobs", type=int, default=1, help="(scene, size) runs in this many processes at once")
    p.add_argument("--name", default=None, help="result name (default ism / ism_quick): runs of parts side by side")
    a = p.parse_args(argv)
    quick = a.quick
    if a.plot_only:
        name = a.name or ("ism_quick" if quick else "ism")
        plot(json.loads((figure_path(name).with_suffix(".json")).read_text())["results"], figure_path(name))
        return
    scenes = (a.scenes or ("cornell_light,cornell" if quick else "cornell_light,cornell,orbit")).split(",")
    sizes = [tuple(int(x) for x in s.split("x")) for s in (a.sizes or ("96x72" if quick else "320x240")).split(",")]
    a.frames = a.frames or (20 if quick else 60)
    a.vpls = [int(x) for x in (a.vpls or ("64,256" if quick else "64,256,1024")).split(",")]
    a.eval_every = 5
    a.eval_every_1024 = 10
    a.pixel_stride = 2 if quick else 4
    a.ref_samples = 64 if quick else 128
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    results = []
    name = a.name or ("ism_quick" if quick else "ism")
    jobs = [(s, w, h) for s in scenes for w, h in sizes]
    if a.jobs > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        done = {}
        with ProcessPoolExecutor(max_workers=min(a.jobs, len(jobs)), initializer=torch.set_num_threads,
                                 initargs=(1,)) as pool:
            futures = {pool.submit(run_scene, s, w, h, a): i for i, (s, w, h) in enumerate(jobs)}
            for f in as_completed(futures):
                done[futures[f]] = f.result()
                print(f"done {jobs[futures[f]]}", flush=True)
                results = [done[i] for i in sorted(done)]
                write_result(name, _payload(a, quick, scenes, sizes, results, t0))  # a partial run keeps what it did
    else:
        for scene_name, w, h in jobs:
            print(f"{scene_name} {w}x{h}", flush=True)
            results.append(run_scene(scene_name, w, h, a))
            write_result(name, _payload(a, quick, scenes, sizes, results, t0))  # a partial run keeps what it did
    payload = _payload(a, quick, scenes, sizes, results, t0)
    path = write_result(name, payload)
    plot(results, figure_path(name))
    print(f"wrote {path} ({payload['wall_s']:.0f} s)")


def _payload(a, quick, scenes, sizes, results, t0) -> dict:
    return {"quick": quick, "scenes": scenes, "sizes": sizes, "frames": a.frames, "vpls": a.vpls,
            "resample_fraction": a.resample, "eval_every": a.eval_every, "eval_every_1024": a.eval_every_1024,
            "pixel_stride": a.pixel_stride, "ref_samples": a.ref_samples, "points": POINTS,
            "ism_settings": {k: getattr(ISMSettings(), k) for k in ("size", "points_per_vpl", "depth_bias",
                                                                      "slope_bias", "min_distance")},
            "temporal_settings": {k: getattr(TemporalISMSettings(), k) for k in (
                "position_weight", "normal_weight", "illumination_weight", "max_confidence")},
            "wall_s": time.perf_counter() - t0, "variants": VARIANTS, "results": results}


if __name__ == "__main__":
    main()
