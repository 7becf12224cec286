"""SSAO and temporal SSAO against ray-traced AO on the ``sculpture`` scene.

    .venv/bin/python -m benchmarks.ssao            # 640x360, 60 frames (first run renders ~15 min)
    .venv/bin/python -m benchmarks.ssao --quick    # 160x90, a small sculpture, 12 frames (< 60 s)
    .venv/bin/python -m benchmarks.ssao --cost-only  # the per-sample row alone (640x360, frame 0's G-buffer)
    .venv/bin/python -m benchmarks.ssao --prepare-ab  # TSSAO-8 / SSAO-32 with prepare_frame compiled vs torch
    .venv/bin/python -m benchmarks.ssao --split   # the per-pass split alone (16 dynamic frames; ssao_split.json)

Writes ``benchmarks/results/ssao[_quick].json`` and ``.png``. G-buffers and references are
rendered once and cached under ``benchmarks/results/cache/`` (gitignored), so reruns only time
the screen-space methods.

What is compared, per frame of the dynamic sequence (moving camera, moving occluder):

* SSAO (``tctorch.techniques.ssao.ssao``) at 8 / 16 / 32 samples (each marched in 4 depth lookups), and
  Crytek's single point per sample (``steps=1``) at 32 samples;
* TSSAO (``TemporalSSAO``) at 4 / 8 new samples per frame, with and without the filter;
* the CPU time per pass of TSSAO-8 and of SSAO-32 (``split``: ``prepare_frame``, the sampler, the
  reprojection taps, the history fetch, the invalidation, the accumulation, the filter);
* the per-sample cost of SSAO-32 on the first frame (``per_sample``): ``ssao`` and its sampling loop
  (``occluded``) by the compiled sampler (``tctorch.core.kernels.ssao_occluded``) and by the torch
  loop (kernels switched off), alternating, same frame and settings, outputs compared; nanoseconds per
  sample of the image (``H * W * 32``, the issue's unit) and per sample actually drawn (hit pixels);
* ``--prepare-ab``: TSSAO-8 and SSAO-32 with ``prepare_frame`` compiled and by its torch path,
  alternating on the first 16 dynamic frames (``ssao_prepare_ab.json``); ``--split``: the per-pass split
  alone on the same frames (``ssao_split.json``);
* the ray-traced reference (``data_gen.reference.ambient_occlusion``, cosine-weighted rays,
  ``max_distance`` = the SSAO radius): two independent estimates with ``rays / 2`` rays each,
  whose mean is the ground truth; their difference gives the reference's own noise, which is
  subtracted in quadrature from the RMSEs (``rmse_corrected``).

Time is measured per call as process CPU time on one torch thread (the box is shared: wall
time is dominated by other processes; both are recorded), median over the frames after the
first. The static view (frame 0 held still) shows TSSAO's convergence against SSAO-32.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import RESULTS, figure_path, machine_info, write_result
from tctorch import Camera, GBuffer
from tctorch.core import kernels
from tctorch.core.frame import FrameStream
from tctorch.techniques.ssao import SSAOSettings, occluded, prepare_frame, sample_kernel, ssao
from tctorch.techniques.tssao import TemporalSSAO, TSSAOSettings

CACHE = RESULTS / "cache"
CONVERGED_SAMPLES = 512  # SSAO samples standing for the converged screen-space estimate (static view)
LAYERS = ("hit", "depth", "normal", "geometric_normal", "object_id", "motion", "prev_depth", "position")


# ------------------------------------------------------------------------------------ data
def _config(args) -> dict:
    return dict(scene="sculpture", width=args.width, height=args.height, subdivisions=args.subdivisions,
                frames=args.frames, rays=args.rays, radius=args.radius)


def _cache_dir(cfg: dict) -> Path:
    name = "ssao_{scene}_{width}x{height}_s{subdivisions}_r{rays}_R{radius}".format(**cfg)
    return CACHE / name


def _save(path: Path, cam: Camera, gb: GBuffer, extra: dict) -> None:
    d = {k: getattr(gb, k) for k in LAYERS}
    d.update(intrinsics=cam.intrinsics, view_from_world=cam.view_from_world, jitter=cam.jitter, **extra)
    tmp = path.with_suffix(".tmp")
    torch.save(d, tmp)
    tmp.replace(path)


def _load(path: Path):
    d = torch.load(path, weights_only=True)
    h, w = d["depth"].shape[-2:]
    cam = Camera(d["intrinsics"], d["view_from_world"], int(w), int(h), d["jitter"])
    gb = GBuffer(**{k: d[k] for k in LAYERS})
    return cam, gb, d


def render_data(cfg: dict, log) -> tuple[list, tuple, dict]:
    """Dynamic frames ``[(camera, gbuffer, ref_a, ref_b)]``, the static view, reference timings."""
    from data_gen.raycast import Renderer
    from data_gen.reference import ambient_occlusion
    from data_gen.scenes import get_scene

    folder = _cache_dir(cfg)
    folder.mkdir(parents=True, exist_ok=True)
    scene = renderer = None
    half = cfg["rays"] // 2
    out, ref_times = [], []

    def cam_at(k):
        return scene.camera(k, cfg["width"], cfg["height"])

    for k in range(cfg["frames"] + 1):  # the last one is the static view of frame 0
        static = k == cfg["frames"]
        path = folder / ("static.pt" if static else f"frame_{k:04d}.pt")
        if not path.exists():
            if scene is None:
                scene = get_scene("sculpture", subdivisions=cfg["subdivisions"])
                renderer = Renderer(scene, threads=2)
            f = 0 if static else k
            cam = cam_at(f)
            prev = (cam, scene.time(f)) if static else (cam_at(f - 1), scene.time(f - 1))
            gb = renderer.render(cam, scene.time(f), prev=prev)
            extra = {}
            if not static:
                w0, c0 = time.perf_counter(), time.process_time()
                extra["ref_a"] = ambient_occlusion(renderer, gb, scene.time(f), rays=half,
                                                   max_distance=cfg["radius"], seed=2 * f)
                extra["ref_b"] = ambient_occlusion(renderer, gb, scene.time(f), rays=half,
                                                   max_distance=cfg["radius"], seed=2 * f + 1)
                extra["ref_wall_s"] = torch.tensor(time.perf_counter() - w0)
                extra["ref_cpu_s"] = torch.tensor(time.process_time() - c0)
            _save(path, cam, gb, extra)
            log(f"rendered {path.name}")
        cam, gb, d = _load(path)
        if static:
            static_view = (cam, gb, out[0][2], out[0][3])
        else:
            out.append((cam, gb, d["ref_a"], d["ref_b"]))
            ref_times.append((float(d["ref_wall_s"]), float(d["ref_cpu_s"])))
    return out, static_view, {"wall_s": statistics.median(t[0] for t in ref_times),
                              "cpu_s_main_thread": statistics.median(t[1] for t in ref_times)}


# ------------------------------------------------------------------------------------ metrics
def rmse(ao: torch.Tensor, ref: torch.Tensor, hit: torch.Tensor) -> float:
    return float(((ao.double() - ref.double())[hit] ** 2).mean().sqrt())


def ref_noise(a: torch.Tensor, b: torch.Tensor, hit: torch.Tensor) -> float:
    """RMS noise of the mean of two independent estimates: ``sqrt(E[(a - b)^2] / 4)``."""
    return float((((a.double() - b.double())[hit] ** 2).mean() / 4.0).sqrt())


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


# ------------------------------------------------------------------------------------ per-sample cost
COST_SAMPLES = 32  # the SSAO-32 row


def per_sample_cost(cam, gb, radius: float, repeats: int) -> dict:
    """SSAO-32 on one frame by the compiled sampler and by the torch loop: CPU seconds (medians of
    ``repeats``, the two paths alternating, each run after the other on the same inputs), ns per sample."""
    s = SSAOSettings(samples=COST_SAMPLES, radius=radius)
    h, w = gb.depth.shape[-2:]
    image_samples, hits = h * w * COST_SAMPLES, int(gb.hit.sum())
    drawn = hits * COST_SAMPLES
    fr = prepare_frame(gb.depth, cam, gb.geometric_normal, s.tile)
    kern = sample_kernel(COST_SAMPLES, s.variant, s.radial, 0, torch.float64)
    runs = {p: dict(ssao=[], occluded=[]) for p in ("compiled", "torch")}
    outs = {}
    for _ in range(repeats):
        for path in ("compiled", "torch"):
            old = kernels.set_enabled(path == "compiled")
            try:
                outs[path], c, _ = timed(lambda: ssao(gb.depth, cam, gb.geometric_normal, s))
                runs[path]["ssao"].append(c)
                _, c, _ = timed(lambda: occluded(fr, kern, s))
                runs[path]["occluded"].append(c)
            finally:
                kernels.set_enabled(old)
    prep = [timed(lambda: prepare_frame(gb.depth, cam, gb.geometric_normal, s.tile))[1] for _ in range(repeats)]
    out = dict(width=w, height=h, samples=COST_SAMPLES, steps=s.steps, hit_pixels=hits, repeats=repeats,
               kernels_available=kernels.available(), equal=bool(torch.equal(outs["compiled"], outs["torch"])),
               prepare_frame_cpu_s_median=statistics.median(prep),
               unit="ns per sample: CPU time / (H * W * 32) (image) or / (hit pixels * 32) (drawn)")
    for path, r in runs.items():
        t, t_occ = statistics.median(r["ssao"]), statistics.median(r["occluded"])
        out[path] = dict(ssao_cpu_s=r["ssao"], occluded_cpu_s=r["occluded"], ssao_cpu_s_median=t,
                         occluded_cpu_s_median=t_occ, ns_per_image_sample=t / image_samples * 1e9,
                         ns_per_drawn_sample=t / drawn * 1e9, occluded_ns_per_drawn_sample=t_occ / drawn * 1e9,
                         occluded_ns_per_step=t_occ / (drawn * s.steps) * 1e9)
    for key in ("ssao", "occluded"):
        a, b = runs["torch"][key], runs["compiled"][key]
        out[f"{key}_speedup_ratio_of_medians"] = statistics.median(a) / statistics.median(b)
        out[f"{key}_speedup_median_of_ratios"] = statistics.median(x / y for x, y in zip(a, b))
    out["target_ns_per_image_sample_le_15"] = out["compiled"]["ns_per_image_sample"] <= 15.0
    out["target_ns_per_drawn_sample_le_15"] = out["compiled"]["ns_per_drawn_sample"] <= 15.0
    return out


def frame0(cfg: dict, log):
    """``(camera, gbuffer)`` of the dynamic sequence's first frame: the cached one, else rendered (no reference)."""
    path = _cache_dir(cfg) / "frame_0000.pt"
    if path.exists():
        cam, gb, _ = _load(path)
        return cam, gb
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene("sculpture", subdivisions=cfg["subdivisions"])
    cam = scene.camera(0, cfg["width"], cfg["height"])
    log("rendering frame 0 (G-buffer only)")
    return cam, Renderer(scene, threads=2).render(cam, scene.time(0))


# ------------------------------------------------------------------------------------ per-pass split
SPLIT_PASSES = (  # (owner, attribute, label): the passes of one TSSAO frame (none nested in another)
    ("tssao", "prepare_frame", "prepare_frame (shared with SSAO)"),
    ("tssao", "occluded", "sampler (occluded, 8 samples)"),
    ("TemporalSSAO", "_reprojection", "reprojection taps"),
    ("tssao", "reproject_accumulation", "history fetch"),
    ("TemporalSSAO", "_moving", "moving-object test"),
    ("TemporalSSAO", "_confidence", "invalidation (region, confidence, pool)"),
    ("tssao", "accumulate", "accumulation"),
    ("tssao", "convergence_filter", "convergence filter"),
)


def pass_split(frames, radius: float, count: int = 16) -> dict:
    """CPU time per pass of TSSAO-8 (each pass timed by wrapping its function) and of SSAO-32
    (``prepare_frame``, ``occluded``), frame by frame over the dynamic frames 0..count-1, the two
    alternating on each frame (so both see the same load); medians over frames 1..count-1. ``other``:
    the rest of the TSSAO frame (the calls between the passes)."""
    import tctorch.techniques.tssao as tssao_module

    owners = {"tssao": tssao_module, "TemporalSSAO": TemporalSSAO}
    spent: dict = {}
    originals = []

    def timer(fn, label):
        def wrapped(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.process_time() - c0
        return wrapped

    s = SSAOSettings(samples=32, radius=radius)
    kern = sample_kernel(32, s.variant, s.radial, 0, torch.float64)
    per_frame, ssao32 = [], []
    for owner, attr, label in SPLIT_PASSES:
        fn = getattr(owners[owner], attr)
        originals.append((owners[owner], attr, fn))
        setattr(owners[owner], attr, timer(fn, label))
    try:
        t, stream = TemporalSSAO(TSSAOSettings(samples=8, radius=radius)), FrameStream()
        for i, (cam, gb, *_) in enumerate(frames[:count]):
            spent.clear()
            _, c, _ = timed(lambda: t.update(stream.next(gb, cam)))
            fr, prep, _ = timed(lambda: prepare_frame(gb.depth, cam, gb.geometric_normal, s.tile))
            _, occ, _ = timed(lambda: occluded(fr, kern, s))
            if i:
                per_frame.append(dict(spent, total=c))
                ssao32.append(dict(prepare_frame=prep, occluded=occ, total=prep + occ))
    finally:
        for owner, attr, fn in originals:
            setattr(owner, attr, fn)
    labels = [p[2] for p in SPLIT_PASSES]
    tssao8 = {n: statistics.median(f.get(n, 0.0) for f in per_frame) for n in labels + ["total"]}
    tssao8["other"] = statistics.median(f["total"] - sum(f.get(n, 0.0) for n in labels) for f in per_frame)
    return dict(unit="CPU seconds, 1 torch thread", frames=len(per_frame), tssao8=tssao8,
                ssao32={n: statistics.median(f[n] for f in ssao32) for n in ("prepare_frame", "occluded", "total")},
                total_ratio_median_of_ratios=statistics.median(a["total"] / b["total"]
                                                               for a, b in zip(per_frame, ssao32)),
                shared="prepare_frame (one per frame; TSSAO's is the current frame's, the previous one's is kept) "
                       "and the compiled sampler (occluded: 8 samples in TSSAO-8, 32 in SSAO-32)")


PREP_AB_FRAMES = 16  # dynamic frames of the prepare_frame A/B (medians over frames 1..15, as the split)


def prepare_ab(frames, radius: float, count: int = PREP_AB_FRAMES) -> dict:
    """TSSAO-8 and SSAO-32 per frame with ``prepare_frame`` compiled and by its torch path (every other
    kernel on in both), the two sides alternating in turn on each dynamic frame 0..count-1, each with its
    own tracker and frame stream (the same work from the same inputs); CPU seconds, medians over frames
    1..count-1, the TSSAO-8 / SSAO-32 ratio of each side (ratio of medians and median of ratios), and
    whether the two sides' AO are equal (``torch.equal``) on every frame."""
    import tctorch.techniques.ssao as ssao_module

    compiled = ssao_module._prepare_native
    sides = ("compiled", "torch")
    trackers = {k: (TemporalSSAO(TSSAOSettings(samples=8, radius=radius)), FrameStream()) for k in sides}
    runs = {k: dict(tssao8=[], ssao32=[]) for k in sides}
    equal = True
    try:
        for i, (cam, gb, *_) in enumerate(frames[:count]):
            out = {}
            for side in sides if i % 2 else sides[::-1]:
                ssao_module._prepare_native = compiled if side == "compiled" else (lambda *a: None)
                t, stream = trackers[side]
                a, c_t, _ = timed(lambda: t.update(stream.next(gb, cam)))
                b, c_s, _ = timed(lambda: ssao(gb.depth, cam, gb.geometric_normal, samples=32, radius=radius))
                out[side] = (a, b)
                if i:
                    runs[side]["tssao8"].append(c_t)
                    runs[side]["ssao32"].append(c_s)
            equal &= all(torch.equal(x, y) for x, y in zip(out["compiled"], out["torch"]))
    finally:
        ssao_module._prepare_native = compiled
    res = dict(unit="CPU seconds, 1 torch thread", frames=len(runs["compiled"]["tssao8"]), equal=bool(equal))
    for side, r in runs.items():
        res[side] = dict(r, tssao8_median=statistics.median(r["tssao8"]), ssao32_median=statistics.median(r["ssao32"]),
                         tssao8_over_ssao32=statistics.median(r["tssao8"]) / statistics.median(r["ssao32"]),
                         tssao8_over_ssao32_median_of_ratios=statistics.median(
                             a / b for a, b in zip(r["tssao8"], r["ssao32"])))
    for key in ("tssao8", "ssao32"):
        a, b = runs["torch"][key], runs["compiled"][key]
        res[f"{key}_speedup_ratio_of_medians"] = statistics.median(a) / statistics.median(b)
        res[f"{key}_speedup_median_of_ratios"] = statistics.median(x / y for x, y in zip(a, b))
    return res


def run_prepare_ab(args) -> dict:
    """The prepare_frame A/B alone (``--prepare-ab``): ``benchmarks/results/ssao_prepare_ab[_quick].json``
    and ``.png``."""
    torch.set_num_threads(args.threads)
    cfg = _config(args)
    cfg["frames"] = min(cfg["frames"], PREP_AB_FRAMES)
    frames, _, _ = render_data(cfg, (lambda *a: None) if args.silent else print)
    result = dict(config=cfg, threads=torch.get_num_threads(), prepare_ab=prepare_ab(frames, args.radius),
                  machine=machine_info())
    name = "ssao_prepare_ab_quick" if args.quick else "ssao_prepare_ab"
    write_result(name, result)
    _plot_ab(result["prepare_ab"], figure_path(name))
    return result


def run_split(args) -> dict:
    """The per-pass split alone (``--split``): ``benchmarks/results/ssao_split[_quick].json`` (no plot: the
    numbers are the result), on the first ``PREP_AB_FRAMES`` dynamic frames."""
    torch.set_num_threads(args.threads)
    cfg = _config(args)
    cfg["frames"] = min(cfg["frames"], PREP_AB_FRAMES)
    frames, _, _ = render_data(cfg, (lambda *a: None) if args.silent else print)
    sp = pass_split(frames, args.radius, len(frames))
    sp["total_ratio_of_medians"] = sp["tssao8"]["total"] / sp["ssao32"]["total"]
    result = dict(config=cfg, threads=torch.get_num_threads(), split=sp, machine=machine_info())
    write_result("ssao_split_quick" if args.quick else "ssao_split", result)
    return result


def _plot_ab(ab: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = range(2)
    for k, side in enumerate(("torch", "compiled")):
        v = [ab[side]["tssao8_median"] * 1e3, ab[side]["ssao32_median"] * 1e3]
        ax.bar([i + 0.4 * k for i in x], v, width=0.4, label=f"prepare_frame {side} "
               f"(TSSAO-8 / SSAO-32 {ab[side]['tssao8_over_ssao32']:.2f}x)")
    ax.set_xticks([i + 0.2 for i in x], ["TSSAO-8", "SSAO-32"])
    ax.set_ylabel("CPU ms / frame (1 thread, median)")
    ax.set_title("prepare_frame compiled vs torch, same run")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ------------------------------------------------------------------------------------ methods
def ssao_methods(radius: float) -> dict:
    m = {f"SSAO-{k}": dict(samples=k) for k in (8, 16, 32)}
    m["SSAO-32 1 step"] = dict(samples=32, steps=1)
    return {name: (lambda cam, gb, kw=kw: ssao(gb.depth, cam, gb.geometric_normal, samples=kw["samples"],
                                              steps=kw.get("steps", 4), radius=radius)) for name, kw in m.items()}


def tssao_settings(radius: float) -> dict:
    return {f"TSSAO-{k}{'' if f else ' no filter'}": TSSAOSettings(samples=k, radius=radius, filter=f)
            for k in (4, 8) for f in (True, False)}


def run_cost(args) -> dict:
    """The per-sample row alone (``--cost-only``): ``benchmarks/results/ssao_cost.json``."""
    torch.set_num_threads(args.threads)
    cfg = _config(args)
    cam, gb = frame0(cfg, (lambda *a: None) if args.silent else print)
    result = dict(config=cfg, threads=torch.get_num_threads(),
                  per_sample=per_sample_cost(cam, gb, args.radius, args.cost_repeats), machine=machine_info())
    write_result("ssao_cost", result)
    return result


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    cfg = _config(args)
    log = (lambda *a: None) if args.silent else print
    frames, static_view, ref_time = render_data(cfg, log)
    r = args.radius
    s_methods, t_settings = ssao_methods(r), tssao_settings(r)
    names = list(s_methods) + list(t_settings)
    per = {n: dict(rmse=[], cpu_s=[], wall_s=[]) for n in names}
    noise = []
    trackers = {n: TemporalSSAO(s) for n, s in t_settings.items()}
    # a stream per tracker: each does all of its own per-frame work (taps, prepared depth), as timed
    streams = {n: FrameStream() for n in trackers}
    last = {}
    for i, (cam, gb, ra, rb) in enumerate(frames):
        ref = 0.5 * (ra + rb)
        hit = gb.hit
        noise.append(ref_noise(ra, rb, hit))
        for n, fn in s_methods.items():
            ao, c, w = timed(lambda: fn(cam, gb))
            per[n]["rmse"].append(rmse(ao, ref, hit)), per[n]["cpu_s"].append(c), per[n]["wall_s"].append(w)
            last[n] = ao
        for n, t in trackers.items():
            frame = streams[n].next(gb, cam)
            ao, c, w = timed(lambda: t.update(frame))
            per[n]["rmse"].append(rmse(ao, ref, hit)), per[n]["cpu_s"].append(c), per[n]["wall_s"].append(w)
            last[n] = ao
        log(f"frame {i}: " + " ".join(f"{n}={per[n]['rmse'][-1]:.4f}" for n in ("SSAO-32", "TSSAO-8")))
    sigma2 = statistics.mean(x * x for x in noise)
    methods = {}
    for n in names:
        p = per[n]
        mean_rmse = statistics.mean(p["rmse"])
        mean_sq = statistics.mean(x * x for x in p["rmse"])
        methods[n] = dict(
            rmse_per_frame=p["rmse"], rmse_mean=mean_rmse, rmse_rms=math.sqrt(mean_sq),
            rmse_corrected=math.sqrt(max(mean_sq - sigma2, 0.0)),  # rms with the reference noise removed
            cpu_s_median=statistics.median(p["cpu_s"][1:] or p["cpu_s"]),
            wall_s_median=statistics.median(p["wall_s"][1:] or p["wall_s"]),
        )
    base = methods["SSAO-32"]["cpu_s_median"]
    for n in names:
        methods[n]["cpu_vs_ssao32"] = methods[n]["cpu_s_median"] / base  # the ratio of medians
        pairs = list(zip(per[n]["cpu_s"], per["SSAO-32"]["cpu_s"]))[1:] or list(zip(per[n]["cpu_s"],
                                                                                     per["SSAO-32"]["cpu_s"]))
        methods[n]["cpu_vs_ssao32_median_of_ratios"] = statistics.median(a / b for a, b in pairs)
        methods[n]["cpu_s_per_frame"] = per[n]["cpu_s"]

    # static view: frame 0 held still
    cam, gb, ra, rb = static_view
    ref, hit = 0.5 * (ra + rb), gb.hit
    static_ao = {n: fn(cam, gb) for n, fn in s_methods.items()}
    static = {n: rmse(a, ref, hit) for n, a in static_ao.items()}
    # the converged screen-space estimate: what SSAO and TSSAO both tend to (their shared bias)
    converged = ssao(gb.depth, cam, gb.geometric_normal, samples=CONVERGED_SAMPLES, radius=r)
    static[f"SSAO-{CONVERGED_SAMPLES}"] = rmse(converged, ref, hit)
    to_converged = {n: rmse(a, converged, hit) for n, a in static_ao.items()}
    curves, curves_to_converged = {}, {}
    for k in (4, 8):
        t, stream = TemporalSSAO(t_settings[f"TSSAO-{k}"]), FrameStream()
        outs = [t.update(stream.next(gb, cam)) for _ in range(args.static_frames)]
        curves[f"TSSAO-{k}"] = [rmse(a, ref, hit) for a in outs]
        curves_to_converged[f"TSSAO-{k}"] = [rmse(a, converged, hit) for a in outs]
    static_noise = ref_noise(ra, rb, hit)

    def corrected(x):
        return math.sqrt(max(x * x - static_noise ** 2, 0.0))

    t8 = methods["TSSAO-8"]
    targets = {
        "tssao8_cpu_le_half_ssao32": t8["cpu_vs_ssao32"] <= 0.5,
        "tssao4_cpu_le_half_ssao32": methods["TSSAO-4"]["cpu_vs_ssao32"] <= 0.5,
        "tssao8_rmse_below_ssao32_dynamic": t8["rmse_mean"] < methods["SSAO-32"]["rmse_mean"],
        "tssao4_rmse_below_ssao32_dynamic": methods["TSSAO-4"]["rmse_mean"] < methods["SSAO-32"]["rmse_mean"],
        "static_tssao8_final_over_ssao32": curves["TSSAO-8"][-1] / static["SSAO-32"],
        "static_tssao8_final_over_ssao32_noise_corrected":
            corrected(curves["TSSAO-8"][-1]) / corrected(static["SSAO-32"]),
        "static_within_one_third_of_ssao32": curves["TSSAO-8"][-1] <= static["SSAO-32"] / 3.0,
        # the same against the converged screen-space AO: the noise part alone
        "static_tssao8_noise_over_ssao32_noise": curves_to_converged["TSSAO-8"][-1] / to_converged["SSAO-32"],
    }
    result = dict(
        config=cfg, quick=args.quick, threads=torch.get_num_threads(),
        timing="process CPU time per call, one torch thread, median over frames 1..F-1 (the box is shared; "
               "wall time is recorded too but is dominated by other processes)",
        reference=dict(rays=cfg["rays"], estimates=2, rays_each=cfg["rays"] // 2, max_distance=r,
                       noise_rms_per_frame=noise, noise_rms=math.sqrt(sigma2),
                       seconds_per_frame_wall=ref_time["wall_s"],
                       embree_threads=2, note="rendered once and cached; wall time of both estimates"),
        methods=methods, static=dict(frames=args.static_frames, ssao=static, tssao=curves,
                                     reference_noise_rms=static_noise,
                                     converged=f"SSAO-{CONVERGED_SAMPLES}", ssao_to_converged=to_converged,
                                     tssao_to_converged=curves_to_converged),
        targets=targets, machine=machine_info(),
        per_sample=per_sample_cost(frames[0][0], frames[0][1], r, args.cost_repeats),
        split=pass_split(frames, r),
    )
    name = "ssao_quick" if args.quick else "ssao"
    write_result(name, result)
    plot(result, frames[-1], last, figure_path(name))
    return result


def plot(result: dict, last_frame, last: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = result["methods"]
    fig, ax = plt.subplots(2, 3, figsize=(17, 9))
    a = ax[0, 0]
    for n, v in m.items():
        a.plot(v["rmse_per_frame"], label=n, ls="-" if n.startswith("TSSAO") else "--")
    a.set_xlabel("frame"), a.set_ylabel("RMSE vs ray-traced AO"), a.set_title("dynamic sequence")
    a.legend(fontsize=7)
    a = ax[0, 1]
    st = result["static"]
    for n, v in st["tssao"].items():
        a.plot(range(1, len(v) + 1), v, label=n)
    for n in ("SSAO-8", "SSAO-32"):
        a.axhline(st["ssao"][n], ls="--", color="gray" if n == "SSAO-8" else "k", label=n)
    a.axhline(st["ssao"]["SSAO-32"] / 3, ls=":", color="k", label="SSAO-32 / 3")
    a.axhline(st["ssao"][st["converged"]], ls="-.", color="g", label=f"{st['converged']} (converged)")
    for n, v in st["tssao_to_converged"].items():
        a.plot(range(1, len(v) + 1), v, ls=":", label=f"{n} vs {st['converged']}")
    a.axhline(st["ssao_to_converged"]["SSAO-32"], ls=":", color="gray", label=f"SSAO-32 vs {st['converged']}")
    a.set_xlabel("frames accumulated"), a.set_ylabel("RMSE"), a.set_title("static view")
    a.legend(fontsize=7)
    a = ax[0, 2]
    for n, v in m.items():
        a.scatter(v["cpu_s_median"] * 1e3, v["rmse_mean"], marker="o" if n.startswith("TSSAO") else "s")
        a.annotate(n, (v["cpu_s_median"] * 1e3, v["rmse_mean"]), fontsize=7)
    a.set_xlabel("CPU ms / frame (1 thread)"), a.set_ylabel("mean RMSE"), a.set_title(
        f"cost vs error (reference: {result['reference']['seconds_per_frame_wall']:.1f} s/frame wall)")
    cam, gb, ra, rb = last_frame
    for a, (title, img) in zip(ax[1], (("ray traced", 0.5 * (ra + rb)), ("SSAO-32", last["SSAO-32"]),
                                       ("TSSAO-8", last["TSSAO-8"]))):
        a.imshow(img[0, 0].float(), cmap="gray_r", vmin=0, vmax=1)
        a.set_title(f"{title} (last frame)"), a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="160x90, subdivisions 6, 12 frames, 64 rays")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--static-frames", type=int, default=40)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--subdivisions", type=int, default=8, help="sculpture icosphere level (8: 1.3 M triangles)")
    p.add_argument("--rays", type=int, default=128, help="reference rays per pixel (two estimates of half)")
    p.add_argument("--radius", type=float, default=0.5, help="AO radius = reference max_distance, world units")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the timed methods")
    p.add_argument("--silent", action="store_true")
    p.add_argument("--cost-only", action="store_true", help="only the per-sample row (frame 0; ssao_cost.json)")
    p.add_argument("--cost-repeats", type=int, default=5, help="repeats of the per-sample row (each path)")
    p.add_argument("--split", action="store_true", help="only the per-pass split (16 frames; ssao_split.json)")
    p.add_argument("--prepare-ab", action="store_true",
                   help="only TSSAO-8 / SSAO-32 with prepare_frame compiled vs torch (16 frames; ssao_prepare_ab.json)")
    args = p.parse_args(argv)
    if args.quick:
        args.width, args.height, args.subdivisions = 160, 90, 6
        args.frames, args.static_frames, args.rays = 12, 16, 64
    if args.prepare_ab:
        res = run_prepare_ab(args)
        if not args.silent:
            ab = res["prepare_ab"]
            for side in ("compiled", "torch"):
                v = ab[side]
                print(f"prepare_frame {side:8s}: TSSAO-8 {v['tssao8_median'] * 1e3:6.1f} ms, SSAO-32 "
                      f"{v['ssao32_median'] * 1e3:6.1f} ms, ratio {v['tssao8_over_ssao32']:.2f}x (median of "
                      f"ratios {v['tssao8_over_ssao32_median_of_ratios']:.2f}x)")
            print(f"equal={ab['equal']}")
        return res
    if args.split:
        res = run_split(args)
        if not args.silent:
            _print_split(res["split"])
        return res
    if args.cost_only:
        res = run_cost(args)
        if not args.silent:
            _print_cost(res["per_sample"])
        return res
    res = run(args)
    if not args.silent:
        _print_cost(res["per_sample"])
        _print_split(res["split"])
        for n, v in res["methods"].items():
            print(f"{n:18s} rmse {v['rmse_mean']:.4f} (rms {v['rmse_rms']:.4f}, noise-corrected "
                  f"{v['rmse_corrected']:.4f})  "
                  f"cpu {v['cpu_s_median'] * 1e3:7.1f} ms  x{v['cpu_vs_ssao32']:.2f} of SSAO-32 "
                  f"(median of ratios x{v['cpu_vs_ssao32_median_of_ratios']:.2f})")
        print("static:", {k: round(v, 4) for k, v in res["static"]["ssao"].items()},
              {k: round(v[-1], 4) for k, v in res["static"]["tssao"].items()})
        print("targets:", res["targets"])
    return res


def _print_split(sp: dict) -> None:
    print("TSSAO-8 per pass (ms):", {k: round(v * 1e3, 1) for k, v in sp["tssao8"].items()})
    print("SSAO-32 (ms):", {k: round(v * 1e3, 1) for k, v in sp["ssao32"].items()},
          f"TSSAO-8 / SSAO-32 per frame: ratio of medians x{sp['tssao8']['total'] / sp['ssao32']['total']:.2f}, "
          f"median of ratios x{sp['total_ratio_median_of_ratios']:.2f}")


def _print_cost(c: dict) -> None:
    print(f"SSAO-32 per sample at {c['width']}x{c['height']} ({c['hit_pixels']} hit pixels), equal={c['equal']}:")
    for path in ("compiled", "torch"):
        v = c[path]
        print(f"  {path:8s} ssao {v['ssao_cpu_s_median'] * 1e3:7.1f} ms = {v['ns_per_image_sample']:6.1f} ns/image "
              f"sample, {v['ns_per_drawn_sample']:6.1f} ns/drawn sample; sampling loop "
              f"{v['occluded_cpu_s_median'] * 1e3:7.1f} ms = {v['occluded_ns_per_drawn_sample']:6.1f} ns/drawn sample")
    print(f"  prepare_frame {c['prepare_frame_cpu_s_median'] * 1e3:.1f} ms; speedup ssao "
          f"{c['ssao_speedup_ratio_of_medians']:.2f}x (median of ratios {c['ssao_speedup_median_of_ratios']:.2f}x)")


if __name__ == "__main__":
    main()
