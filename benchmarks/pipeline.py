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

Writes benchmarks/results/pipeline.json and pipeline.png (``--quick``: pipeline_quick.*, 192x108, 24
frames).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.pipeline import FramePipeline
from tctorch.techniques.tssao import DEFAULT_FILTER_SAMPLES, TemporalSSAO
from tctorch.utils.metrics import psnr
from tctorch.utils.shading import fbm

SCENES = ("static", "orbit")
FULL = dict(width=640, height=360, frames=60)
QUICK = dict(width=192, height=108, frames=24)
CAP = 8.0  # frames: the cache's history cap (a pixel at the cap may count as converged)
AO_SAMPLES = 8  # TSSAO's k
AO_MAX_SAMPLES = DEFAULT_FILTER_SAMPLES  # TSSAO's cap n_max (128, 16 frames, the default 500 would take 63):
#                                          at the cap its filter is off, so a static frame draws no sample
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


THRESHOLD = 0.5 / 255.0  # the pipeline's default convergence bound (DEFAULT_CONVERGED_ERROR)
SWEEP = (("error", 1.0), ("error", 2.0), ("change", 0.5), ("change", 1.0))  # (converged_test, bound / THRESHOLD)
OFF = dict(static=False, camera_only=False, converged=False)


def make_pipe(ao: bool, **kw) -> FramePipeline:
    techniques = {"ao": TemporalSSAO(samples=AO_SAMPLES, max_samples=AO_MAX_SAMPLES)} if ao else {}
    return FramePipeline(techniques, cache=ReprojectionCache(accumulate=AccumulateSettings(alpha=0.1, max_length=CAP)),
                         **kw)


def run(frames, modes: dict[str, dict], ao: bool = True) -> dict:
    """The frames through one pipeline per mode (``{name: PipelineSettings overrides}``), in lockstep;
    per mode the figures of the module notes, and the largest on/off output differences."""
    pipes = {m: make_pipe(ao, **kw) for m, kw in modes.items()}
    stats = {m: dict(wall=[], cpu=[], shade_cpu=[], shaded=[], taps=[], quality=[]) for m in modes}
    diff = {"cache": 0.0, "ao": 0.0}
    steady = int(2 * CAP)  # frames from which every still pixel has had time to converge
    for f, (gb, cam) in enumerate(frames):
        outs = {}
        for m, pipe in pipes.items():
            st = stats[m]
            c0, t0 = time.process_time(), time.perf_counter()
            pipe.begin(gb, cam)
            out = torch.zeros(1, 3, *gb.shape[1:])
            c1 = time.process_time()
            pipe.shade(lambda rows, pix, f=f: shade_rows(rows, f), out, layers=("position", "normal"))
            st["shade_cpu"].append(time.process_time() - c1)
            res = pipe.finish(out)
            st["wall"].append(time.perf_counter() - t0)
            st["cpu"].append(time.process_time() - c0)
            st["shaded"].append(pipe.record.shaded)
            st["taps"].append(pipe.record.tap_sets)
            if f >= CAP:
                st["quality"].append(float(psnr(torch.where(gb.hit, res["cache"], 0.0), full_image(gb))))
            outs[m] = res
        if f >= steady and "on" in outs and "off" in outs:
            for k in outs["on"]:
                diff[k] = max(diff[k], float((outs["on"][k] - outs["off"][k]).abs().max()))
    result = {}
    for m, pipe in pipes.items():
        st, recs = stats[m], pipe.records[1:]
        steps = {k: statistics.median(r.seconds[k] for r in recs) for k in recs[0].seconds}
        result[m] = dict(
            frame_s=statistics.median(st["wall"][1:]), frame_steady_s=statistics.median(st["wall"][steady:]),
            cpu_steady_s=statistics.median(st["cpu"][steady:]),
            shade_cpu_steady_s=statistics.median(st["shade_cpu"][steady:]), steps_s=steps,
            shaded_mean=statistics.mean(st["shaded"][1:]), shaded_steady=statistics.mean(st["shaded"][steady:]),
            pixels=recs[0].pixels, background_mean=statistics.mean(r.background for r in recs),
            tap_sets=sorted(set(st["taps"][1:])), psnr_db=statistics.mean(st["quality"]),
            ao_reused_steady=statistics.mean(r.reused.get("ao", 0) for r in recs[steady - 1:]),
            scene_static=sorted({str(r.scene_static) for r in recs}),
            skipped=sorted({k for r in recs for k in r.skipped}))
    if "on" in modes and "off" in modes:
        result["max_abs_diff_on_off_steady"] = diff if ao else {"cache": diff["cache"]}
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="192x108, 24 frames")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default torch's; 1 on a machine shared with other jobs)")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = QUICK if args.quick else FULL
    torch.manual_seed(0)
    result = {"command": "python -m benchmarks.pipeline" + (" --quick" if args.quick else "")
              + (f" --threads {args.threads}" if args.threads is not None else ""), "config": cfg,
              "machine": machine_info(), "scenes": {}}
    for name in SCENES:
        frames = render(name, cfg)
        r = run(frames, {"on": {}, "off": OFF})
        on, off = r["on"], r["off"]
        result["scenes"][name] = {
            "on": on, "off": off, "max_abs_diff_on_off_steady": r["max_abs_diff_on_off_steady"],
            "shaded_ratio_off_over_on": off["shaded_mean"] / max(on["shaded_mean"], 1.0),
            "steady_shaded_ratio_off_over_on": off["shaded_steady"] / max(on["shaded_steady"], 1.0),
            "psnr_on_minus_off_db": on["psnr_db"] - off["psnr_db"],
            "time_ratio_on_over_off": on["frame_s"] / off["frame_s"]}
        for mode, x in (("on", on), ("off", off)):
            print(f"{name:9s} skips {mode:3s}: {x['frame_s'] * 1e3:8.1f} ms/frame ({x['frame_steady_s'] * 1e3:.1f} "
                  f"wall, {x['cpu_steady_s'] * 1e3:.1f} cpu from frame {int(2 * CAP)}), shaded {x['shaded_mean']:9.0f} "
                  f"({x['shaded_steady']:.0f}) of {x['pixels']} px ({x['background_mean']:.0f} background), "
                  f"PSNR {x['psnr_db']:.2f} dB, tap sets {x['tap_sets']}, AO reused {x['ao_reused_steady']:.0f} px, "
                  f"steps {', '.join(f'{k} {v * 1e3:.1f} ms' for k, v in x['steps_s'].items())}")
        print(f"{name:9s} max |on - off| from frame {int(2 * CAP)}: {r['max_abs_diff_on_off_steady']}")
        if name == "orbit":
            # the convergence test's trade-off: shaded pixels against PSNR (the cache alone: TSSAO does
            # not change the shade mask)
            modes = {"off": OFF} | {f"{t} {k:g}": dict(converged_test=t, converged_error=k * THRESHOLD)
                                   for t, k in SWEEP}
            sw = run(frames, modes, ao=False)
            result["scenes"][name]["sweep"] = {
                m: dict(shaded_steady=x["shaded_steady"], psnr_db=x["psnr_db"],
                        shaded_ratio_off_over_on=sw["off"]["shaded_steady"] / max(x["shaded_steady"], 1.0),
                        psnr_minus_off_db=x["psnr_db"] - sw["off"]["psnr_db"])
                for m, x in sw.items() if m != "off"}
            for m, x in result["scenes"][name]["sweep"].items():
                print(f"orbit sweep {m:10s}: shaded off/on {x['shaded_ratio_off_over_on']:.2f}x, "
                      f"PSNR on - off {x['psnr_minus_off_db']:+.3f} dB")
    s, o = result["scenes"]["static"], result["scenes"]["orbit"]
    targets = {
        "static cost with skips <= 0.1 x orbit's": s["on"]["frame_steady_s"] / o["on"]["frame_steady_s"],
        "static cost with skips <= 0.1 x orbit's (CPU time)": s["on"]["cpu_steady_s"] / o["on"]["cpu_steady_s"],
        "orbit shaded pixels off / on >= 1.5": o["steady_shaded_ratio_off_over_on"],
        "orbit |PSNR on - off| < 0.1 dB": abs(o["psnr_on_minus_off_db"]),
    }
    passed = {"static cost with skips <= 0.1 x orbit's": lambda v: v <= 0.1,
              "static cost with skips <= 0.1 x orbit's (CPU time)": lambda v: v <= 0.1,
              "orbit shaded pixels off / on >= 1.5": lambda v: v >= 1.5,
              "orbit |PSNR on - off| < 0.1 dB": lambda v: v < 0.1}
    result["targets"] = {k: dict(value=v, passed=passed[k](v)) for k, v in targets.items()}
    # what the static frame's cost is made of: the shader's call on the refreshed pixels (its fixed
    # per-call cost: ~100 torch ops per octave) against the rest of the frame
    result["static_on_cpu_split_s"] = dict(frame=s["on"]["cpu_steady_s"], shader_call=s["on"]["shade_cpu_steady_s"],
                                           rest=s["on"]["cpu_steady_s"] - s["on"]["shade_cpu_steady_s"],
                                           orbit_frame=o["on"]["cpu_steady_s"])
    print("static (skips on) CPU per frame: {frame:.4f} s, of which the shader's call on the refreshed pixels "
          "{shader_call:.4f} s, the rest {rest:.4f} s; orbit {orbit_frame:.4f} s"
          .format(**result["static_on_cpu_split_s"]))
    for k, v in result["targets"].items():
        print(f"{'PASS' if v['passed'] else 'FAIL'}  {k}: {v['value']:.3g}")
    name = "pipeline_quick" if args.quick else "pipeline"
    print(f"wrote {write_result(name, result)}")
    plot(result, figure_path(name))
    return 0


def plot(result: dict, path) -> None:
    """CPU time per frame by scene and mode; the convergence test's shaded pixels against PSNR (orbit)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    a = ax[0]
    names = list(result["scenes"])
    for k, mode in enumerate(("on", "off")):
        a.bar([i + 0.4 * k for i in range(len(names))],
              [result["scenes"][n][mode]["cpu_steady_s"] * 1e3 for n in names], 0.4, label=f"skips {mode}")
    split = result.get("static_on_cpu_split_s")
    if split:
        a.bar([0], [split["shader_call"] * 1e3], 0.4, color="none", hatch="//", edgecolor="k",
              label="of it: the shader's call on the refreshed pixels")
    a.set_xticks([i + 0.2 for i in range(len(names))], names)
    a.set_ylabel("CPU ms / frame (steady)"), a.set_title("per-frame cost"), a.legend(fontsize=8)
    a = ax[1]
    sweep = result["scenes"].get("orbit", {}).get("sweep", {})
    for m, x in sweep.items():
        a.scatter(x["shaded_ratio_off_over_on"], x["psnr_minus_off_db"])
        a.annotate(m, (x["shaded_ratio_off_over_on"], x["psnr_minus_off_db"]), fontsize=8)
    a.axvline(1.5, ls=":", color="k"), a.axhline(-0.1, ls=":", color="k")
    a.set_xlabel("shaded pixels, skips off / on"), a.set_ylabel("PSNR on - off (dB)")
    a.set_title("orbit: convergence test (targets dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
