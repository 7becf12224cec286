"""G-buffer + motion rendering speed on the 1.3 M-triangle ``sculpture`` scene.

Beside :meth:`data_gen.raycast.Renderer.render` (all G-buffer layers, backward and forward
motion) the same camera rays are traced, in the same run, by:

* raw Embree (embreex ``run``, one scene holding every object placed at the frame's time, built
  outside the timing), on one thread and on two threads (two halves of the rays);
* the renderer's own tracing pass alone (hits only: ray generation, static scene, moving
  occluder behind its bounding-sphere test);
* trimesh's ``intersects_first`` (its Embree-backed ray API when embreex is installed, which it
  is here; the pure-python one would be orders of magnitude slower);
* Open3D ``RaycastingScene.cast_rays`` only if ``import open3d`` works (it is skipped with a note
  otherwise).

Reported: median seconds per frame (wall clock and process CPU time), Mrays/s, and the ratios
render / raw two-thread trace (target <= 1.3) and trimesh / render (target >= 2). On a loaded
machine the wall-clock two-thread gain vanishes; the CPU-time ratios still measure the work. Run ``python -m benchmarks.raycast``
(``--quick``: 640x360 only). Other processes on this 2-core machine make absolute times noisy;
the ratios are from one run.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from benchmarks.common import figure_path, machine_info, time_fn, write_result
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

        rays = renderer._camera_rays(cam)
        methods = {
            "raw_embree_1_thread": raw1,
            "raw_embree_2_threads": raw2,
            "renderer_trace_only": lambda: renderer._trace_np(rays, t),
            "renderer_gbuffer_motion": lambda: renderer.render(cam, t, prev=prev, next=nxt),
            "trimesh_intersects_first": lambda: intersector.intersects_first(o_world, d),
        }
        if o3d_scene is not None:
            rays_o3d = o3d.core.Tensor(np.concatenate([o_world, d], 1).astype(np.float32))
            methods["open3d_cast_rays"] = lambda: o3d_scene.cast_rays(rays_o3d)
        res = {}
        for name, fn in methods.items():
            r = time_fn(fn, warmup=1, repeats=repeats if not name.startswith("trimesh") else max(2, repeats // 2))
            res[name] = {"median_s": r["median_s"], "min_s": r["min_s"], "cpu_median_s": r["cpu_median_s"],
                         "mrays_per_s": n / r["median_s"] / 1e6}
        gb = renderer.render(cam, t, prev=prev, next=nxt)
        row = {
            "width": w, "height": h, "rays": n, "hit_fraction": float(gb.hit.float().mean()),
            "methods": res,
            "render_over_raw_2_threads": res["renderer_gbuffer_motion"]["median_s"] / res["raw_embree_2_threads"]["median_s"],
            "trace_over_raw_2_threads": res["renderer_trace_only"]["median_s"] / res["raw_embree_2_threads"]["median_s"],
            "trimesh_over_render": res["trimesh_intersects_first"]["median_s"] / res["renderer_gbuffer_motion"]["median_s"],
            "two_thread_speedup_raw": res["raw_embree_1_thread"]["median_s"] / res["raw_embree_2_threads"]["median_s"],
            # CPU seconds (all threads): the work done, independent of how busy the machine is
            "cpu_render_over_raw": res["renderer_gbuffer_motion"]["cpu_median_s"] / res["raw_embree_2_threads"]["cpu_median_s"],
            "cpu_trace_over_raw": res["renderer_trace_only"]["cpu_median_s"] / res["raw_embree_2_threads"]["cpu_median_s"],
            "cpu_trimesh_over_render": res["trimesh_intersects_first"]["cpu_median_s"] / res["renderer_gbuffer_motion"]["cpu_median_s"],
        }
        rows.append(row)
        print(f"{w}x{h}: " + ", ".join(f"{k} {v['median_s'] * 1e3:.1f} ms ({v['mrays_per_s']:.2f} Mrays/s)"
                                       for k, v in res.items()))
        print(f"  wall: render / raw 2-thread = {row['render_over_raw_2_threads']:.2f} (target <= 1.3), "
              f"trimesh / render = {row['trimesh_over_render']:.2f} (target >= 2), "
              f"raw 2-thread speed-up {row['two_thread_speedup_raw']:.2f}")
        print(f"  cpu:  render / raw = {row['cpu_render_over_raw']:.2f}, trace / raw = {row['cpu_trace_over_raw']:.2f}, "
              f"trimesh / render = {row['cpu_trimesh_over_render']:.2f}")
    pool.shutdown()
    return {
        "scene": "sculpture", "frame": FRAME, "triangles": renderer.triangles,
        "scene_build_s": t_scene, "renderer_build_s": t_build, "repeats": repeats,
        "trimesh_api": trimesh_api, "open3d": open3d_note, "rows": rows,
        "targets": {"render_over_raw_2_threads": 1.3, "trimesh_over_render": 2.0},
        "note": "2-core machine shared with other jobs: absolute times are noisy; ratios are from one run",
        "machine": machine_info(),
    }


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
    ax.set_title(f"sculpture ({result['triangles'] / 1e6:.2f} M triangles): render / raw 2-thread = "
                 + ", ".join(f"{r['render_over_raw_2_threads']:.2f}" for r in rows))
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="640x360 only, 3 repeats (< 60 s)")
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    sizes = [(640, 360)] if args.quick else [(640, 360), (1920, 1080)]
    result = run(sizes, args.repeats or (3 if args.quick else 5))
    path = write_result("raycast", result)
    plot(result, figure_path("raycast"))
    print(f"wrote {path} and {figure_path('raycast')}")


if __name__ == "__main__":
    main()
