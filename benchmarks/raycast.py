"""G-buffer + motion rendering speed on the 1.3 M-triangle ``sculpture`` scene.

Beside :meth:`data_gen.raycast.Renderer.render` (all G-buffer layers, backward and forward
motion) the same camera rays are traced, in the same run, by:

* raw Embree (embreex ``run``, one scene holding every object placed at the frame's time, built
  outside the timing), on one thread and on two threads (two halves of the rays);
* the renderer's own tracing pass alone (hits only: ray generation, static scene, moving
  occluder behind its bounding-sphere test);
* the renderer with its numpy G-buffer path (``native=False``: the reference for, and fallback
  of, the compiled per-pixel kernel that ``render`` uses by default);
* trimesh's ``intersects_first`` (its Embree-backed ray API when embreex is installed, which it
  is here; the pure-python one would be orders of magnitude slower);
* Open3D ``RaycastingScene.cast_rays`` only if ``import open3d`` works (it is skipped with a note
  otherwise).

Reported: median seconds per frame (wall clock and process CPU time), Mrays/s, and the ratios
render / raw two-thread trace (target <= 1.3) and trimesh / render (target >= 2), each the
median over rounds of the per-round ratio (every round runs every method once, so load drifts
hit all alike). Run ``python -m benchmarks.raycast`` (``--quick``: 640x360 only, written as ``raycast_quick.*``).

Reading the numbers on a shared machine: with ``sched_autogroup`` on (recorded), the kernel
shares the CPU between sessions, not threads, so while two or more other sessions are busy this
process gets well under two cores whatever its thread count: the raw two-thread trace is then no
faster than one thread, wall clock ~ CPU time for every method, and the wall-clock targets (which
assume two free cores: trimesh is single-threaded) cannot show. The CPU-time ratios measure the
work and are what to compare; on two free cores the wall-clock render / raw ratio is about the CPU
ratio (both split the rays over two threads; the raw halves are 6-10% unequal, the renderer's
chunks balanced), and trimesh / render about twice the CPU ratio.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from benchmarks.common import figure_path, machine_info, median_ratio, time_interleaved, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene

FRAME = 12  # a frame with the occluder in view


def _merged_world(scene, t):
    vs, fs, base = [], [], 0
    for i, o in enumerate(scene.objects):
        m = scene.world_from_object(i, t)
        v = np.asarray(o.mesh.vertices) @ m[:3, :3].T + m[:3, 3]
        vs.append(v)
        fs.append(np.asarray(o.mesh.faces) + base)
        base += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def run(sizes, repeats: int) -> dict:
    import trimesh
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    t0 = time.perf_counter()
    scene = get_scene("sculpture")
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    renderer = Renderer(scene, threads=2)
    t_build = time.perf_counter() - t0
    t = scene.time(FRAME)
    verts, faces = _merged_world(scene, t)
    raw = rtcore_scene.EmbreeScene(robust=False)
    TriangleMesh(raw, (verts - renderer.origin).astype(np.float32), faces.astype(np.int32))
    tm = trimesh.Trimesh(verts, faces, process=False)
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector as TrimeshIntersector
        trimesh_api = "trimesh.ray.ray_pyembree (Embree-backed)"
    except ImportError:  # pragma: no cover - embreex is a dependency
        from trimesh.ray.ray_triangle import RayMeshIntersector as TrimeshIntersector
        trimesh_api = "trimesh.ray.ray_triangle (pure python)"
    intersector = TrimeshIntersector(tm)
    try:
        import open3d as o3d
        o3d_scene = o3d.t.geometry.RaycastingScene()
        o3d_scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        open3d_note = "open3d " + o3d.__version__
    except ImportError:
        o3d_scene = None
        open3d_note = "skipped: open3d is not installed"
    pool = ThreadPoolExecutor(2)
    rows = []
    for w, h in sizes:
        cam = scene.camera(FRAME, w, h)
        prev = (scene.camera(FRAME - 1, w, h), scene.time(FRAME - 1))
        nxt = (scene.camera(FRAME + 1, w, h), scene.time(FRAME + 1))
        o, d = cam.rays_world(jittered=False, origin_offset=renderer.origin)
        o = np.ascontiguousarray(o.reshape(-1, 3).numpy())
        d = np.ascontiguousarray(d.reshape(-1, 3).numpy())
        o_world = o.astype(np.float64) + renderer.origin
        n = len(o)
        half = n // 2

        def raw1():
            raw.run(o, d, output=1)

        def raw2():
            a = pool.submit(raw.run, o[:half], d[:half], None, "INTERSECT", 1)
            b = pool.submit(raw.run, o[half:], d[half:], None, "INTERSECT", 1)
            a.result()
            b.result()

        def render_numpy():
            renderer.native = False
            try:
                renderer.render(cam, t, prev=prev, next=nxt)
            finally:
                renderer.native = None

        methods = {
            "raw_embree_1_thread": raw1,
            "raw_embree_2_threads": raw2,
            "renderer_trace_only": lambda: renderer._trace_np(renderer._camera_rays(cam), t),
            "renderer_gbuffer_motion": lambda: renderer.render(cam, t, prev=prev, next=nxt),
            "renderer_gbuffer_motion_numpy": render_numpy,
            "trimesh_intersects_first": lambda: intersector.intersects_first(o_world, d),
        }
        if o3d_scene is not None:
            rays_o3d = o3d.core.Tensor(np.concatenate([o_world, d], 1).astype(np.float32))
            methods["open3d_cast_rays"] = lambda: o3d_scene.cast_rays(rays_o3d)
        times = time_interleaved(methods, rounds=repeats, warmup=1)
        res = {name: {"median_s": r["median_s"], "min_s": min(r["all_s"]), "cpu_median_s": r["cpu_median_s"],
                      "mrays_per_s": n / r["median_s"] / 1e6} for name, r in times.items()}
        gb = renderer.render(cam, t, prev=prev, next=nxt)

        def ratio(a, b, key):
            return median_ratio(times, a, b, key)

        rg, raw_2 = "renderer_gbuffer_motion", "raw_embree_2_threads"
        tr, tm = "renderer_trace_only", "trimesh_intersects_first"
        row = {
            "width": w, "height": h, "rays": n, "hit_fraction": float(gb.hit.float().mean()),
            "native_kernel": renderer._native_on(),
            "methods": res,
            "render_over_raw_2_threads": ratio(rg, raw_2, "all_s"),
            "trace_over_raw_2_threads": ratio(tr, raw_2, "all_s"),
            "trimesh_over_render": ratio(tm, rg, "all_s"),
            "two_thread_speedup_raw": ratio("raw_embree_1_thread", raw_2, "all_s"),
            # CPU seconds (all threads): the work done, independent of how busy the machine is
            "cpu_render_over_raw": ratio(rg, raw_2, "all_cpu_s"),
            "cpu_render_numpy_over_raw": ratio("renderer_gbuffer_motion_numpy", raw_2, "all_cpu_s"),
            "cpu_trace_over_raw": ratio(tr, raw_2, "all_cpu_s"),
            "cpu_trimesh_over_render": ratio(tm, rg, "all_cpu_s"),
        }
        rows.append(row)
        print(f"{w}x{h}: " + ", ".join(f"{k} {v['median_s'] * 1e3:.1f} ms ({v['mrays_per_s']:.2f} Mrays/s)"
                                       for k, v in res.items()))
        print(f"  wall: render / raw 2-thread = {row['render_over_raw_2_threads']:.2f} (target <= 1.3), "
              f"trimesh / render = {row['trimesh_over_render']:.2f} (target >= 2), "
              f"raw 2-thread speed-up {row['two_thread_speedup_raw']:.2f}")
        print(f"  cpu:  render / raw = {row['cpu_render_over_raw']:.2f} "
              f"(numpy path {row['cpu_render_numpy_over_raw']:.2f}), "
              f"trace / raw = {row['cpu_trace_over_raw']:.2f}, trimesh / render = {row['cpu_trimesh_over_render']:.2f}")
    pool.shutdown()
    return {
        "scene": "sculpture", "frame": FRAME, "triangles": renderer.triangles,
        "scene_build_s": t_scene, "renderer_build_s": t_build, "repeats": repeats,
        "trimesh_api": trimesh_api, "open3d": open3d_note, "rows": rows,
        "targets": {"render_over_raw_2_threads": 1.3, "trimesh_over_render": 2.0},
        "note": ("2-core machine shared with other jobs: absolute times are noisy; ratios are per-round medians "
                 "from one run; compare the cpu_* ratios (see the module doc on sched_autogroup)"),
        "sched_autogroup": _autogroup(),
        "machine": machine_info(),
    }


def _autogroup() -> str | None:
    """``/proc/sys/kernel/sched_autogroup_enabled`` ("1": CPU shared per session), None if unknown."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip()
    except OSError:
        return None


def plot(result: dict, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    names = list(rows[0]["methods"])
    fig, ax = plt.subplots(figsize=(9, 4.5))
    x = np.arange(len(names))
    wbar = 0.8 / len(rows)
    for k, row in enumerate(rows):
        vals = [row["methods"][m]["mrays_per_s"] for m in names]
        ax.bar(x + k * wbar, vals, wbar, label=f"{row['width']}x{row['height']}")
    ax.set_xticks(x + wbar * (len(rows) - 1) / 2)
    ax.set_xticklabels([m.replace("_", "\n") for m in names], fontsize=8)
    ax.set_ylabel("Mrays/s (median)")
    ax.set_title(f"sculpture ({result['triangles'] / 1e6:.2f} M triangles): render / raw 2-thread CPU = "
                 + ", ".join(f"{r['cpu_render_over_raw']:.2f}" for r in rows), fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="640x360 only (< 60 s)")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved rounds")
    args = ap.parse_args(argv)
    sizes = [(640, 360)] if args.quick else [(640, 360), (1920, 1080)]
    result = run(sizes, args.repeats)
    name = "raycast_quick" if args.quick else "raycast"  # a quick run never overwrites the full results
    path = write_result(name, result)
    plot(result, figure_path(name))
    print(f"wrote {path} and {figure_path(name)}")


if __name__ == "__main__":
    main()
