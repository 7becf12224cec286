"""Sweep of TemporalISM's confidence settings on cached ISM estimates (how the defaults were chosen).

    .venv/bin/python -m benchmarks.ism_sweep                # cornell_light, cornell, orbit; 160x120; 60 frames
    .venv/bin/python -m benchmarks.ism_sweep --quick        # the same scenes, 80x60, 30 frames

Writes ``benchmarks/results/ism_sweep[_quick].json``.

Per scene the ISM estimates of every frame (64 and 256 VPLs, a fresh VPL set each frame, seed 0),
the path-traced reference (b) on every 5th frame (every 2nd pixel in x and y) and ISM with 1024
VPLs on every 10th frame are computed once, exactly as in ``benchmarks.ism``; then every setting of
the grid runs ``TemporalISM`` over the same estimates and is scored by the issue's three targets:
flicker ratio (temporal / ISM at equal VPLs), after-glow ratio (error over the pixels whose
reference changed by more than 10 % in 5 frames, temporal / ISM) and temporal 256 against ISM 1024
(RMSE vs (b), both on ISM 1024's frames). One setting is chosen for all scenes (never per scene):
the one that meets the most targets over all scenes and VPL counts (after-glow ratios at most 1.5
required), then the smallest worst margin (the largest over scenes of ``max(3 x flicker ratio,
RMSE ratio)``: the target closest to failing decides), then the smallest mean of the normalised
ratios (each target's measure over its bound).

Breakdown (``--breakdown``): for the first setting, per scene and frame pair, the flicker
(``warped_flicker``'s sum of absolute changes) split over pixels of moving objects (the surface
point moved more than 5e-3 units since the previous frame), pixels that were cache misses in the
previous frame (fresh: disocclusions), and the rest; and which confidence term limited each pixel
(the largest of ``e_pos``, ``e_norm``, ``e_ill``, or none: confidence at ``c_B``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import statistics
import time

import torch

from benchmarks.common import write_result
from benchmarks.ism import AFTERGLOW_CHANGE, AFTERGLOW_LAG, POINTS, _luma, _scene, _subset
from data_gen.raycast import Renderer
from data_gen.reference import path_traced_indirect
from data_gen.vpl import SurfaceSampler, VPLSampler
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings, fetch
from tctorch.techniques.ism import (
    ISMSettings,
    TemporalISM,
    TemporalISMSettings,
    _luminance,
    build_ism,
    indirect,
)
from tctorch.utils.metrics import rmse

MOVED = 5e-3  # world units: a surface point that moved more than this since the previous frame is "moving"
#               (object motion; the bilinear reprojection of positions on the static surfaces stays below it)


def cache_scene(name: str, width: int, height: int, frames: int, stride: int, ref_samples: int) -> dict:
    scene = _scene(name)
    r = Renderer(scene, threads=2)
    surf = SurfaceSampler(scene, POINTS, seed=0)
    settings = ISMSettings()
    cams, gbs = [], []
    for k in range(frames):
        def cam(j):
            return scene.camera(j, width, height)
        gbs.append(r.render(cam(k), scene.time(k), prev=(cam(k - 1), scene.time(k - 1))))
        cams.append(cam(k))
    evals = list(range(0, frames, 5))
    subs = {k: _subset(gbs[k], stride) for k in evals}
    ref = {k: path_traced_indirect(r, subs[k], scene.time(k), samples=ref_samples) for k in evals}
    est = {}
    for n in (64, 256):
        sampler = VPLSampler(r, n, seed=0, resample_fraction=1.0)
        est[n] = []
        for k in range(frames):
            vp = sampler.vpls(scene.time(k))
            est[n].append(indirect(gbs[k], vp, build_ism(vp, surf.points(scene.time(k)), settings)))
            sampler.advance()
    c = {"cams": cams, "gbs": gbs, "subs": subs, "ref": ref, "est": est}
    c["ism1024"] = ism_1024(name, c, stride)
    return c


def ism_1024(name: str, c: dict, stride: int) -> dict:
    """``{frame: RMSE vs (b)}`` of ISM with 1024 VPLs on every 10th frame (as in ``benchmarks.ism``)."""
    scene = _scene(name)
    r = Renderer(scene, threads=2)
    surf = SurfaceSampler(scene, POINTS, seed=0)
    sampler = VPLSampler(r, 1024, seed=0, resample_fraction=1.0)
    out = {}
    for k, gb in enumerate(c["gbs"]):
        if k % 10 == 0:
            vp = sampler.vpls(scene.time(k))
            e = indirect(gb, vp, build_ism(vp, surf.points(scene.time(k)), ISMSettings()))
            out[k] = float(rmse(e[..., ::stride, ::stride], c["ref"][k], c["subs"][k].hit))
        sampler.advance()
    return out


def score(c: dict, stride: int, settings: list, breakdown: bool = False) -> list:
    """Per entry of ``settings`` (a dict of TemporalISM overrides; None = plain ISM), at 64 and 256 VPLs:
    rmse_b, flicker, after-glow. All entries run side by side on one frame stream (the taps are shared)."""
    outs = [{} for _ in settings]
    for n, ests in c["est"].items():
        tisms = [TemporalISM(**v) if v is not None else None for v in settings]
        stream = FrameStream()
        acc = [{"flk": [], "rm": [], "rm_frames": [], "glow": [], "prev": None, "prev_valid": None,
                "parts": {"moving": 0.0, "fresh": 0.0, "rest": 0.0, "pixels": 0.0},
                "terms": {"pos": 0, "norm": 0, "ill": 0, "none": 0}} for _ in settings]
        for k, e in enumerate(ests):
            frame = stream.next(c["gbs"][k], c["cams"][k])
            taps = frame.taps(ReprojectSettings()) if k > 0 else None
            for tism, st in zip(tisms, acc):
                img = tism.update(frame, e) if tism is not None else e
                if taps is not None:
                    d = (img - fetch(st["prev"], taps)).abs().mean(1, keepdim=True)
                    v = taps.valid
                    st["flk"].append(float(d[v].mean()))
                    if breakdown:
                        _breakdown(st, frame, c["gbs"][k - 1], taps, d, e, tism)
                st["prev"] = img
                st["prev_valid"] = (taps.valid if tism is None else tism.confidence > 0) if taps is not None \
                    else torch.zeros_like(img[:, :1], dtype=torch.bool)
                if k in c["ref"]:
                    sub = c["subs"][k]
                    s_img = img[..., ::stride, ::stride]
                    st["rm"].append(float(rmse(s_img, c["ref"][k], sub.hit)))
                    st["rm_frames"].append(k)
                    if k - AFTERGLOW_LAG in c["ref"]:
                        y0, y1 = _luma(c["ref"][k - AFTERGLOW_LAG]), _luma(c["ref"][k])
                        g = sub.hit & ((y1 - y0).abs() > AFTERGLOW_CHANGE * y1.clamp_min(1e-6))
                        if bool(g.any()):
                            st["glow"].append(float(rmse(s_img, c["ref"][k], g)))
        for out, st, tism in zip(outs, acc, tisms):
            out[n] = {"rmse_b": statistics.mean(st["rm"]), "rmse_b_per_frame": dict(zip(st["rm_frames"], st["rm"])),
                      "flicker": statistics.mean(st["flk"]),
                      "afterglow": statistics.mean(st["glow"]) if st["glow"] else None}
            if breakdown:
                px = max(st["parts"]["pixels"], 1.0)
                out[n]["flicker_parts"] = {k: v / px for k, v in st["parts"].items() if k != "pixels"}
                if tism is not None:
                    tot = max(1, sum(st["terms"].values()))
                    out[n]["limited_by"] = {k: v / tot for k, v in st["terms"].items()}
    return outs


def _breakdown(st: dict, frame, prev_gb, taps, d: torch.Tensor, e: torch.Tensor, tism) -> None:
    """Adds this pair's flicker per region and the limiting confidence term to ``st``."""
    gb, v = frame.gbuffer, taps.valid
    pp = fetch(prev_gb.position, taps)
    moved = torch.linalg.vector_norm(gb.position - pp, dim=1, keepdim=True) > MOVED
    fresh = ~fetch(st["prev_valid"].float(), taps).gt(0.5) & ~moved
    for key, m in (("moving", moved), ("fresh", fresh), ("rest", ~moved & ~fresh)):
        st["parts"][key] += float(d[v & m].sum())
    st["parts"]["pixels"] += float(v.sum())
    if tism is None:
        return
    s = tism.settings
    hist = fetch(st["prev"], taps)
    pn = fetch(prev_gb.normal, taps)
    ep = s.position_weight * torch.linalg.vector_norm(gb.position - pp, dim=1, keepdim=True)
    en = s.normal_weight * (1 - (gb.normal * pn).sum(1, keepdim=True))
    y, yh = _luminance(e), _luminance(hist)
    top = torch.maximum(y, yh).clamp_min(1e-6)
    ei = s.illumination_weight * (((y - yh).abs() / top) ** 3).clamp(0, 1)
    mx, arg = torch.cat([ep, en, ei], 1).max(1, keepdim=True)
    limited = v & (mx > 0.05)
    for j, key in enumerate(("pos", "norm", "ill")):
        st["terms"][key] += int((limited & (arg == j)).sum())
    st["terms"]["none"] += int((v & ~limited).sum())


def judge(ism: dict, tem: dict, ism1024: dict) -> dict:
    """The targets' ratios (each met at <= 1 after scaling by its bound) of one setting on one scene."""
    j = {}
    for n in (64, 256):
        j[f"flicker {n}"] = tem[n]["flicker"] / ism[n]["flicker"]
        j[f"afterglow {n}"] = (tem[n]["afterglow"] / ism[n]["afterglow"]) if ism[n]["afterglow"] else None
        j[f"rmse {n} vs ism"] = tem[n]["rmse_b"] / ism[n]["rmse_b"]
    frames = sorted(ism1024)  # both scored on ISM 1024's frames
    j["rmse 256 vs ism 1024"] = (statistics.mean(tem[256]["rmse_b_per_frame"][k] for k in frames)
                                 / statistics.mean(ism1024[k] for k in frames))
    j["met"] = (sum(j[f"flicker {n}"] <= 1 / 3 for n in (64, 256))
                + sum(j[f"afterglow {n}"] is None or j[f"afterglow {n}"] <= 2 for n in (64, 256))
                + sum(j[f"rmse {n} vs ism"] < 1 for n in (64, 256))
                + (j["rmse 256 vs ism 1024"] <= 1))
    j["margin"] = max(3 * j["flicker 64"], 3 * j["flicker 256"], j["rmse 256 vs ism 1024"])
    j["mean"] = statistics.mean([3 * j["flicker 64"], 3 * j["flicker 256"], j["rmse 256 vs ism 1024"],
                                 j["rmse 64 vs ism"], j["rmse 256 vs ism"]]
                                + [j[f"afterglow {n}"] / 2 for n in (64, 256) if j[f"afterglow {n}"] is not None])
    j["glow_ok"] = all(j[f"afterglow {n}"] is None or j[f"afterglow {n}"] <= 1.5 for n in (64, 256))
    return j


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--scenes", default="cornell_light,cornell,orbit")
    p.add_argument("--size", default=None, help="WxH (default 160x120, quick 80x60)")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--breakdown", action="store_true", help="only the flicker / confidence breakdown")
    p.add_argument("--cache-dir", default=None, help="keep the per-scene estimates and references there")
    p.add_argument("--grid", default=None, help='JSON object of lists overriding the grid\'s entries')
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    w, h = (int(x) for x in (a.size or ("80x60" if a.quick else "160x120")).split("x"))
    frames = a.frames or (30 if a.quick else 60)
    stride, ref_samples = 2, 64 if a.quick else 128
    grid = {"position_weight": [0.0, 1.0, 3.0, 10.0], "normal_weight": [4.0],
            "illumination_weight": [0.0, 0.1, 0.5], "max_confidence": [0.8, 0.85, 0.9, 0.95]}
    if a.grid:
        grid.update(json.loads(a.grid))
    keys = list(grid)
    sets = [dict(zip(keys, vals)) for vals in itertools.product(*grid.values())]
    t0 = time.perf_counter()
    caches = {}
    for s in a.scenes.split(","):
        path = a.cache_dir and pathlib.Path(a.cache_dir) / f"ism_sweep_{s}_{w}x{h}_{frames}.pt"
        if path and path.exists():
            caches[s] = torch.load(path, weights_only=False)
            if not isinstance(caches[s]["ism1024"], dict):  # a cache from before the per-frame figures
                caches[s]["ism1024"] = ism_1024(s, caches[s], stride)
                torch.save(caches[s], path)
        else:
            caches[s] = cache_scene(s, w, h, frames, stride, ref_samples)
            if path:
                torch.save(caches[s], path)
        print(f"cached {s} {w}x{h} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.breakdown:
        out = {}
        for s, c in caches.items():
            res = score(c, stride, [None, {}, *sets], breakdown=True)
            out[s] = {"ism": res[0], "temporal defaults": res[1],
                      "grid": [{"settings": v, "scores": r} for v, r in zip(sets, res[2:])]}
            print(s, json.dumps(out[s], indent=1), flush=True)
        write_result("ism_sweep_breakdown_quick" if a.quick else "ism_sweep_breakdown", {
            "quick": a.quick, "size": [w, h], "frames": frames, "moved_threshold": MOVED,
            "defaults": {k: getattr(TemporalISMSettings(), k) for k in grid}, "scenes": out,
            "wall_s": time.perf_counter() - t0})
        return
    per_scene = {s: score(c, stride, [None, *sets]) for s, c in caches.items()}
    base = {s: r[0] for s, r in per_scene.items()}
    rows = []
    for i, v in enumerate(sets):
        res = {s: per_scene[s][i + 1] for s in caches}
        judged = {s: judge(base[s], res[s], caches[s]["ism1024"]) for s in caches}
        rows.append({"settings": v, "scores": res, "judged": judged,
                     "met": sum(j["met"] for j in judged.values()),
                     "margin": max(j["margin"] for j in judged.values()),
                     "mean": statistics.mean(j["mean"] for j in judged.values()),
                     "glow_ok": all(j["glow_ok"] for j in judged.values())})
        print(v, rows[-1]["met"], f"{rows[-1]['margin']:.3f}", rows[-1]["glow_ok"], "  ".join(
            f"{s}: " + " ".join(f"{k.replace(' vs ', '/').replace('rmse 256/ism 1024', 'r1024')} {x:.2f}"
                                for k, x in j.items() if isinstance(x, float) and " " in k)
            for s, j in judged.items()), flush=True)
    ok = [r for r in rows if r["glow_ok"]] or rows
    best = min(ok, key=lambda r: (-r["met"], r["margin"], r["mean"]))
    print("chosen", best["settings"], best["met"], best["margin"])
    write_result("ism_sweep_quick" if a.quick else "ism_sweep", {
        "quick": a.quick, "size": [w, h], "frames": frames, "pixel_stride": stride, "ref_samples": ref_samples,
        "scenes": list(caches), "ism1024_rmse_b_per_frame": {s: c["ism1024"] for s, c in caches.items()},
        "ism": base, "grid": grid, "rows": rows, "chosen": best["settings"],
        "rule": "most targets met over all scenes and VPL counts (after-glow ratio <= 1.5 everywhere), "
                "then the smallest worst max(3 x flicker ratio, temporal 256 / ISM 1024 RMSE), "
                "then the smallest mean over scenes of the mean normalised ratio (3 x flicker ratio, "
                "after-glow ratio / 2, RMSE ratios)",
        "wall_s": time.perf_counter() - t0})


if __name__ == "__main__":
    main()
