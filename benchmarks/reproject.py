"""One frame of reproject + validate + accumulate at 1920x1080, beside the bandwidth limit and kornia.

Run:  .venv/bin/python -m benchmarks.reproject [--quick] [--threads N]

The frame: an analytic scene (floor, wall, two spheres, one moving) seen by a moving camera,
its G-buffer (depth, normal, object id, hit, backward motion, prev_depth) made by the analytic
ray caster of tests/tctorch/analytic.py. Timed, interleaved round by round, medians:

* ``copy``: ``dst.copy_(src)`` of as many bytes as the reprojection pass reads + writes
  (``bytes_pass``: sample RGB, current motion/prev_depth/normal/id/hit, previous depth/normal/
  id/hit, history mean RGB + length + weight_sq, new history, valid mask); ``copy_half`` copies
  half of that, so that its memory traffic (read + write) equals the pass's.
* ``cache_update``: ``ReprojectionCache.update`` (bilinear, all five miss tests, RGB history,
  no moments) of a new frame of its ``FrameStream`` — the compiled fused kernel when available,
  preallocated, in place. Before each timed update the stream is fed the first frame (untimed),
  so that every timed update reprojects the real pair (frame 1 onto frame 0), never a frame onto
  itself.
* ``cache_update_moments``: the same with the second moment (8 history channels).
* ``cache_update_torch``: the same through the pure-torch path (``set_native(False)``).
* ``reproject_fn``: the functional ``reproject`` (taps + fetch, allocating its outputs).
* ``fetch_rgb``: ``fetch`` of the RGB history through precomputed taps (the 4-tap gather with
  per-tap validation already folded into the weights) into a preallocated output.
* ``static_update``: a frame with zero motion and equal cameras (identity, no fetch).
* ``grid_sample``: bilinear ``grid_sample`` of the RGB history alone (no validation).
* ``kornia_warp``: ``kornia.geometry.depth.warp_frame_depth`` of the RGB history (no mask).

The two like-for-like peer comparisons (issue 17), same inputs, same run:

* from depth + poses (no motion vectors): ``full_from_depth`` is tctorch's whole path — the
  camera motion and previous-view depth from this frame's depth and the two poses
  (``motion_from_depth``), then the cache update on them (taps with all five miss tests, fetch,
  EMA); ``kornia_warp_ema`` is ``warp_frame_depth`` (which derives the warp from the same depth,
  pose and intrinsics, validates nothing) + the same EMA in torch (``torch.lerp`` by the cache's
  alpha into a preallocated output). Target: kornia_warp_ema / full_from_depth >= 3.
  ``motion_from_depth`` alone is timed too.
* from motion vectors: ``cache_update`` against ``grid_sample_lerp``, bilinear ``grid_sample``
  of the RGB history at the motion vectors + the same ``torch.lerp`` (the floor of any torch
  implementation, which validates nothing and keeps no history length). Target:
  cache_update / grid_sample_lerp <= 1.5.

The same on consecutive rendered frames (issue 17: "on the analytic frame pair and on consecutive
rendered orbit frames alike"): frames 1 and 2 of the built-in ``orbit`` scene (camera orbiting,
objects moving, ~35 % background), ray-cast by ``data_gen.raycast.Renderer`` at the same size, only
the layers the cache reads kept, planar and contiguous as a renderer hands them over:
``cache_update_orbit`` (frame 2 onto frame 1, primed with frame 1 before each timed call),
``grid_sample_lerp_orbit``, ``full_from_depth_orbit`` and ``kornia_warp_ema_orbit`` as above on that
pair. Its pass moves as many bytes as the analytic pair's (the same layers and sizes), so
``copy_half`` is its equal-traffic copy too (checked).

The copy baselines: ``copy`` moves twice the pass's traffic (reads + writes ``bytes_pass`` each),
``copy_half`` the same traffic as the pass (the target: cache_update <= 2.5x copy_half).

Results: benchmarks/results/reproject.json and reproject.png. Targets: cache_update <= 2.5x
copy_half (equal traffic); the peer targets above. The machine is shared with other jobs: absolute times are
noisy, ratios within one round less so (we report the median of the per-round ratios, and the
ratio of the minima, the least disturbed runs, too).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.common import figure_path, machine_info, write_result

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tctorch"))

from tctorch import FrameStream, GBuffer, ReprojectionCache
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.camera import pixel_to_ndc
from tctorch.core.reproject import (
    fetch,
    motion_from_depth,
    native_available,
    previous_coordinates,
    reproject,
    reprojection_taps,
    set_native,
)

from analytic import camera_at, default_scene


def make_frames(w: int, h: int):
    sc = default_scene()
    c0 = camera_at((0.0, -1.0, 0.0), (0.0, 0.0, 8.0), w, h)
    c1 = camera_at((0.08, -1.02, 0.05), (0.07, 0.0, 8.0), w, h)
    g0 = sc.render(c0, 0.0, prev=(c0, -1.0))
    g1 = sc.render(c1, 1.0, prev=(c0, 0.0))
    # a renderer hands over contiguous planar layers
    g0, g1 = (GBuffer(**{k: v.contiguous() for k, v in g.layers().items()}) for g in (g0, g1))
    return c0, c1, g0, g1


ORBIT_LAYERS = ("hit", "depth", "motion", "prev_depth", "normal", "object_id")  # what the cache reads


def render_orbit_pair(w: int, h: int):
    """Frames 1 and 2 of ``orbit`` at ``w`` x ``h``: ``(cam1, cam2, gbuffer1, gbuffer2)``, each G-buffer
    with the layers the cache reads, contiguous planar ``(1, C, h, w)`` (motion: backward, pixels)."""
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene("orbit")
    renderer = Renderer(scene)
    out = []
    for k in (1, 2):
        cam = scene.camera(k, w, h)
        gb = renderer.render(cam, scene.time(k), prev=(scene.camera(k - 1, w, h), scene.time(k - 1)))
        out.append((cam, GBuffer(**{n: t.contiguous() for n, t in gb.items() if n in ORBIT_LAYERS})))
    (c1, g1), (c2, g2) = out
    return c1, c2, g1, g2


def nbytes(*ts) -> int:
    return sum(t.numel() * t.element_size() for t in ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="960x540, fewer rounds (< 60 s)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    ap.add_argument("--rounds", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (960, 540) if args.quick else (1920, 1080)
    rounds = args.rounds or (9 if args.quick else 15)
    t0 = time.time()
    c0, c1, g0, g1 = make_frames(w, h)
    g = torch.Generator().manual_seed(0)
    sample0 = torch.rand(1, 3, h, w, generator=g)
    sample = torch.rand(1, 3, h, w, generator=g)
    native = native_available()

    def cache(moments, first=None):
        # each cache runs on its own stream: every timed call is one more frame after the last;
        # prime() feeds it frame 0 (untimed), so that the timed call reprojects frame 1 onto frame 0
        fg, fc = first or (g0, c0)
        c = ReprojectionCache(accumulate=AccumulateSettings(moments=moments))
        stream = FrameStream()
        c.update(stream.next(fg, fc), sample0)
        c.prime = lambda: c.update(stream.next(fg, fc), sample0)
        return lambda gb, cam: c.update(stream.next(gb, cam), sample), c

    caches = {"cache_update": cache(False), "cache_update_moments": cache(True)}
    torch_cache, torch_cache_obj = cache(False)
    static_cache, _ = cache(False)
    depth_cache, depth_cache_obj = cache(False)
    o1, o2, og1, og2 = render_orbit_pair(w, h)
    orbit_cache, orbit_cache_obj = cache(False, (og1, o1))
    orbit_depth_cache, orbit_depth_cache_obj = cache(False, (og1, o1))
    alpha = AccumulateSettings().alpha  # the EMA weight of the peers' torch.lerp (the cache's default)
    g_static = GBuffer(**{**g0.layers(), "motion": torch.zeros_like(g0.motion), "prev_depth": g0.depth})

    # bytes the pass must move (float32 RGB history + length + weight_sq)
    def traffic(cur, prev, c):
        """(bytes read, bytes written) of the cache ``c``'s pass over the pair (cur, prev)."""
        state = c.state().packed()
        return (nbytes(sample, cur.motion, cur.prev_depth, cur.normal, cur.object_id, cur.hit,
                       prev.depth, prev.normal, prev.object_id, prev.hit, *state), nbytes(*state, c.valid))

    main_cache = caches["cache_update"][1]
    read, written = traffic(g1, g0, main_cache)
    bytes_pass = read + written
    bytes_orbit = sum(traffic(og2, og1, orbit_cache_obj))
    if bytes_orbit != bytes_pass:
        raise RuntimeError(f"the orbit pass moves {bytes_orbit} bytes, the analytic one {bytes_pass}: "
                           "copy_half is not its equal-traffic copy")
    src = torch.rand(bytes_pass // 4)
    dst = torch.empty_like(src)
    src_half, dst_half = src[: bytes_pass // 8], dst[: bytes_pass // 8]

    # kornia and grid_sample on the same frame
    import kornia
    hist_rgb = sample0.clone()
    k = c1.intrinsics.float()
    prev_from_cur = c0.view_from_view(c1).float()
    depth_kornia = torch.where(g1.hit, g1.depth, torch.zeros_like(g1.depth))
    grid = pixel_to_ndc(previous_coordinates(g1.motion).permute(0, 2, 3, 1), h, w)
    gs_out = torch.empty(1, 3, h, w)
    taps_rgb = reprojection_taps(g1, g0, camera=c1, prev_camera=c0)

    ema_out = torch.empty(1, 3, h, w)

    def peer_calls(g, cam, prev_cam, cache_call):
        """The like-for-like calls on the pair (``g`` seen by ``cam``, the history by ``prev_cam``):
        tctorch's full path from depth + poses (through ``cache_call``), kornia's warp + EMA, and
        grid_sample + lerp at the motion vectors."""
        kk, pfc = cam.intrinsics.float(), prev_cam.view_from_view(cam).float()
        dk = torch.where(g.hit, g.depth, torch.zeros_like(g.depth))

        def full():
            motion, prev_depth = motion_from_depth(g.depth, cam, prev_cam)
            cache_call(GBuffer(**{**g.layers(), "motion": motion, "prev_depth": prev_depth}), cam)

        def kornia_ema():
            torch.lerp(kornia.geometry.depth.warp_frame_depth(hist_rgb, dk, pfc, kk), sample, alpha, out=ema_out)

        def gs_lerp():
            grid_ = pixel_to_ndc(previous_coordinates(g.motion).permute(0, 2, 3, 1), h, w)
            torch.lerp(torch.nn.functional.grid_sample(hist_rgb, grid_, align_corners=False), sample, alpha,
                       out=ema_out)

        return full, kornia_ema, gs_lerp

    full_from_depth, kornia_warp_ema, grid_sample_lerp = peer_calls(g1, c1, c0, depth_cache)
    full_from_depth_orbit, kornia_warp_ema_orbit, grid_sample_lerp_orbit = peer_calls(og2, o2, o1,
                                                                                      orbit_depth_cache)

    def run_torch_cache():
        old = set_native(False)
        try:
            torch_cache(g1, c1)
        finally:
            set_native(old)

    methods = {
        "copy": lambda: dst.copy_(src),
        "copy_half": lambda: dst_half.copy_(src_half),
        "cache_update": lambda: caches["cache_update"][0](g1, c1),
        "cache_update_moments": lambda: caches["cache_update_moments"][0](g1, c1),
        "reproject_fn": lambda: reproject(hist_rgb, g1, g0, camera=c1, prev_camera=c0),
        "fetch_rgb": lambda: fetch(hist_rgb, taps_rgb, out=gs_out),
        "static_update": lambda: static_cache(g_static, c0),
        "grid_sample": lambda: gs_out.copy_(torch.nn.functional.grid_sample(hist_rgb, grid, align_corners=False)),
        "kornia_warp": lambda: kornia.geometry.depth.warp_frame_depth(hist_rgb, depth_kornia, prev_from_cur, k),
        "motion_from_depth": lambda: motion_from_depth(g1.depth, c1, c0),
        "full_from_depth": full_from_depth,
        "kornia_warp_ema": kornia_warp_ema,
        "grid_sample_lerp": grid_sample_lerp,
        "cache_update_orbit": lambda: orbit_cache(og2, o2),
        "full_from_depth_orbit": full_from_depth_orbit,
        "kornia_warp_ema_orbit": kornia_warp_ema_orbit,
        "grid_sample_lerp_orbit": grid_sample_lerp_orbit,
    }
    # untimed, before each timed call: the caches see frame 0 first (a real frame pair)
    prime = {"cache_update": caches["cache_update"][1].prime,
             "cache_update_moments": caches["cache_update_moments"][1].prime,
             "cache_update_torch": torch_cache_obj.prime, "full_from_depth": depth_cache_obj.prime,
             "cache_update_orbit": orbit_cache_obj.prime, "full_from_depth_orbit": orbit_depth_cache_obj.prime}
    slow = {"cache_update_torch": run_torch_cache}
    if not args.quick:
        methods.update(slow)
    for name, fn in methods.items():  # warm-up (compiles the native kernels, faults the pages in)
        prime.get(name, lambda: None)()
        fn()
    times = {name: [] for name in methods}
    for _ in range(rounds):
        for name, fn in methods.items():
            if name in slow and len(times[name]) >= 3:
                continue
            prime.get(name, lambda: None)()
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    med = {name: statistics.median(v) for name, v in times.items()}
    best = {name: min(v) for name, v in times.items()}
    per_round = lambda a, b: statistics.median(x / y for x, y in zip(times[a], times[b]))  # noqa: E731
    ratios = {
        "cache_update_over_copy": med["cache_update"] / med["copy"],
        "cache_update_over_copy_per_round": per_round("cache_update", "copy"),
        "cache_update_over_copy_half": med["cache_update"] / med["copy_half"],
        "cache_update_moments_over_copy": med["cache_update_moments"] / med["copy"],
        "kornia_over_cache_update": med["kornia_warp"] / med["cache_update"],
        "kornia_over_cache_update_per_round": per_round("kornia_warp", "cache_update"),
        "grid_sample_over_cache_update": med["grid_sample"] / med["cache_update"],
        "grid_sample_over_fetch_rgb": med["grid_sample"] / med["fetch_rgb"],
        "static_over_copy": med["static_update"] / med["copy"],
        # the like-for-like peers (see the module doc)
        "kornia_warp_ema_over_full_from_depth": med["kornia_warp_ema"] / med["full_from_depth"],
        "kornia_warp_ema_over_full_from_depth_per_round": per_round("kornia_warp_ema", "full_from_depth"),
        "cache_update_over_grid_sample_lerp": med["cache_update"] / med["grid_sample_lerp"],
        "cache_update_over_grid_sample_lerp_per_round": per_round("cache_update", "grid_sample_lerp"),
        "full_from_depth_over_copy_half": med["full_from_depth"] / med["copy_half"],
        "cache_update_over_copy_half_per_round": per_round("cache_update", "copy_half"),
        "reproject_fn_over_copy": med["reproject_fn"] / med["copy"],
        # the rendered orbit pair (same traffic as the analytic pass: the same copy_half)
        "orbit_cache_update_over_copy_half": med["cache_update_orbit"] / med["copy_half"],
        "orbit_cache_update_over_copy_half_per_round": per_round("cache_update_orbit", "copy_half"),
        "orbit_kornia_warp_ema_over_full_from_depth": med["kornia_warp_ema_orbit"] / med["full_from_depth_orbit"],
        "orbit_kornia_warp_ema_over_full_from_depth_per_round": per_round("kornia_warp_ema_orbit",
                                                                          "full_from_depth_orbit"),
        "orbit_cache_update_over_grid_sample_lerp": med["cache_update_orbit"] / med["grid_sample_lerp_orbit"],
        "orbit_cache_update_over_grid_sample_lerp_per_round": per_round("cache_update_orbit", "grid_sample_lerp_orbit"),
    }
    ratios["cache_update_over_copy_min"] = best["cache_update"] / best["copy"]
    ratios["kornia_over_cache_update_min"] = best["kornia_warp"] / best["cache_update"]
    if "cache_update_torch" in med:
        ratios["torch_path_over_cache_update"] = med["cache_update_torch"] / med["cache_update"]
    valid_fraction = float(main_cache.valid.float().mean())
    orbit_valid_fraction = float(orbit_cache_obj.valid.float().mean())
    result = {
        "size": [w, h], "rounds": rounds, "native_kernels": native, "bytes_pass": bytes_pass,
        "bytes_read": read, "bytes_written": written,
        "median_ms": {k: v * 1e3 for k, v in med.items()}, "min_ms": {k: v * 1e3 for k, v in best.items()},
        "all_ms": {k: [x * 1e3 for x in v] for k, v in times.items()},
        "ratios": ratios,
        "targets": {"cache_update_over_copy_half_max": 2.5, "kornia_warp_ema_over_full_from_depth_min": 3.0,
                    "cache_update_over_grid_sample_lerp_max": 1.5},
        "valid_fraction": valid_fraction, "orbit_valid_fraction": orbit_valid_fraction,
        "orbit_hit_fraction": float(og2.hit.float().mean()), "wall_s": time.time() - t0, "machine": machine_info(),
        "command": "python -m benchmarks.reproject" + (" --quick" if args.quick else "")
        + (f" --threads {args.threads}" if args.threads else ""),
    }
    name = ("reproject_quick" if args.quick else "reproject") + (f"_t{args.threads}" if args.threads else "")
    path = write_result(name, result)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(med)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.barh(names, [med[n] * 1e3 for n in names], color=["0.6" if n.startswith("copy") else "C0" for n in names])
    ax.set_xscale("log")
    ax.set_xlabel(f"ms per frame, {w}x{h}, {torch.get_num_threads()} threads (median of {rounds})")
    ax.set_title(f"reproject + validate + accumulate: {ratios['cache_update_over_copy_half']:.2f}x copy_half; "
                 f"kornia+EMA / full path {ratios['kornia_warp_ema_over_full_from_depth']:.2f}, "
                 f"cache / grid_sample+lerp {ratios['cache_update_over_grid_sample_lerp']:.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(figure_path(name), dpi=100)
    print(f"wrote {path}")
    for k_, v in med.items():
        print(f"  {k_:24s} {v * 1e3:9.2f} ms (min {best[k_] * 1e3:8.2f})")
    for k_, v in ratios.items():
        print(f"  {k_:36s} {v:7.2f}")


if __name__ == "__main__":
    main()
