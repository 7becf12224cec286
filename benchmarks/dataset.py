"""Dataset generation and reading: throughput, scaling, bytes per frame, reference noise, memory.

Run ``.venv/bin/python -m benchmarks.dataset [--quick]``; writes ``benchmarks/results/dataset.json``
(``dataset_quick.json`` with ``--quick``) and the PNG beside it.

What is measured (all in one run, so ratios compare like with like):

* generation frames/s of ``tcgen dataset`` (:func:`data_gen.dataset.generate_dataset`) at 640x360
  (320x180 with ``--quick``): one process with 1 ray-casting thread, one process with 2
  ray-casting threads (the renderer's default; torch runs single-threaded in a generator), a
  local pool of 2 worker processes with 1 thread each, and a
  Dask ``LocalCluster`` of 2 worker processes (``threads_per_worker=1``) with 1 renderer thread
  each. Each worker runs with ``threads=1`` so that 2 workers use the 2 cores exactly once. The
  pool's time includes starting its processes (spawn + import, ``import_seconds`` below); the
  Dask workers are started and have imported the code before timing (a cluster is long-lived).
  ``reference_samples`` is reduced (16; 4 quick) to keep the run short: it sets the cost per
  frame, not the scaling. Besides wall-clock frames/s, each mode records the CPU seconds per
  frame of all its processes: on a machine shared with other jobs the wall-clock speedup says how
  much CPU the scheduler granted, while ``cpu_efficiency_vs_1_process`` (CPU per frame of one
  process / CPU per frame of the mode; 1 = no parallel overhead) says what 2 idle cores would give
  (``2 x efficiency``). ``machine_scaling`` runs a CPU-only loop in 1 and in 2 processes before
  and after the modes: the speedup 2 processes could get at that time (2 on an idle 2-core
  machine); ``speedup_vs_machine_scaling`` is the generation's speedup as a fraction of it.
* bytes per frame of a dataset: plain (float32), ``--compress`` (float16 shading, albedo and
  normal), with ``--lowres 2``, and for comparison what zlib (level 1) would make of a plain file
  (not offered: a zlib container cannot be sliced lazily).
* read throughput of :class:`tctorch.utils.data.SequenceDataset` (window 4, a denoiser's layers) in a
  ``DataLoader`` with 0 and 2 workers: windows/s and MB/s of returned tensors (page cache warm),
  beside the plain ``read()`` bandwidth of the same files.
* the residual noise of the reference: two references of one frame with independent seeds,
  RMS(a - b) / sqrt(2) at hit pixels, for several ``reference_samples``; and the 1-sample noise.
* peak RSS (full run only) of generating 2 and 8 frames: memory holds one frame, not the file.

Timings on this shared 2-core machine are noisy (other jobs run beside it); see ``load_average``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib

import torch

from benchmarks.common import figure_path, machine_info, write_result
from data_gen.dataset import DatasetSettings, generate_dataset
from data_gen.raycast import Renderer, render_sequence
from data_gen.scenes import get_scene
from data_gen.shading_model import shade_frame
from tctorch.utils.data import SequenceDataset

READ_LAYERS = ["noisy", "albedo", "normal", "depth", "motion", "stable", "reference"]  # a denoiser's inputs + target
ZLIB_LEVEL = 1  # fastest zlib level: the cheapest container compression one could offer
GENERATION_REPEATS = 3  # full run: the generation modes are repeated; medians of same-run ratios


def _tmp() -> str:
    return tempfile.mkdtemp(prefix="tcbench-dataset-")


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished (joined) children, user + system."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _worker_cpu(client) -> float:
    """Summed CPU seconds (user + system) of the Dask workers' processes so far."""
    def cpu():
        import psutil
        c = psutil.Process().cpu_times()
        return c.user + c.system
    return sum(client.run(cpu).values())


def _generate(settings: DatasetSettings, client=None, **kw) -> dict:
    out = _tmp()
    try:
        c0 = _cpu_seconds() + (_worker_cpu(client) if client is not None else 0.0)
        t0 = time.perf_counter()
        if client is not None:
            kw["scheduler"] = client
        s = generate_dataset(out, settings, progress=False, **kw)
        s["wall_seconds"] = time.perf_counter() - t0
        s["cpu_seconds"] = _cpu_seconds() + (_worker_cpu(client) if client is not None else 0.0) - c0
        return s
    finally:
        shutil.rmtree(out, ignore_errors=True)


def import_seconds() -> float:
    """Wall seconds for a fresh Python process to import data_gen.dataset (a worker's start-up)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import data_gen.dataset"], check=True)
    return time.perf_counter() - t0


BURN_ITERATIONS = 5_000_000  # pure-Python loop of ~0.3-0.5 s: the machine's own 2-process scaling


def _burn(n: int) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - t0


def machine_scaling() -> dict:
    """Throughput of 2 processes over 1 on a CPU-only loop, now: what 2 workers can get at best.

    On an idle 2-core machine it is ~2; other jobs on the machine lower it.
    """
    import multiprocessing
    one = _burn(BURN_ITERATIONS)
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_burn, [1000, 1000])  # start-up outside the timing
        t0 = time.perf_counter()
        pool.map(_burn, [BURN_ITERATIONS] * 2)
        wall = time.perf_counter() - t0
    return {"one_process_s": one, "two_processes_wall_s": wall, "speedup": 2 * one / wall,
            "load_average": os.getloadavg()[0]}


def bench_generation(size, sequences, frames, samples) -> dict:
    w, h = size
    settings = DatasetSettings(scenes=("orbit",), sequences=sequences, frames=frames, width=w, height=h,
                               reference_samples=samples)
    total = sequences * frames
    out = {"size": f"{w}x{h}", "sequences": sequences, "frames_per_sequence": frames,
           "reference_samples": samples, "modes": {}, "machine_scaling_before": machine_scaling()}
    print(f"  machine: 2 processes give {out['machine_scaling_before']['speedup']:.2f}x on a CPU loop", flush=True)

    def record(name, s, **extra):
        out["modes"][name] = {"seconds": s["wall_seconds"], "frames": s["frames_generated"],
                              "frames_per_second": total / s["wall_seconds"],
                              "cpu_seconds_per_frame": s["cpu_seconds"] / total, **extra}
        print(f"  {name:28s} {total / s['wall_seconds']:.3f} frames/s ({s['wall_seconds']:.1f} s), "
              f"{s['cpu_seconds'] / total:.2f} CPU s/frame, load {os.getloadavg()[0]:.1f}", flush=True)

    record("1 process, 1 thread", _generate(settings, workers=1, threads=1), workers=1, threads=1)
    record("1 process, 2 ray threads", _generate(settings, workers=1, threads=2), workers=1, threads=2)
    record("pool of 2, 1 thread each", _generate(settings, workers=2, threads=1), workers=2, threads=1)
    from distributed import Client, LocalCluster
    t0 = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=50) as cluster, Client(cluster) as client:
        client.run(lambda: __import__("data_gen.dataset"))
        out["dask_cluster_start_seconds"] = time.perf_counter() - t0
        record("Dask LocalCluster of 2", _generate(settings, client=client, threads=1), workers=2, threads=1)
    out["machine_scaling_after"] = machine_scaling()
    print(f"  machine: 2 processes give {out['machine_scaling_after']['speedup']:.2f}x on a CPU loop", flush=True)
    ideal = 0.5 * (out["machine_scaling_before"]["speedup"] + out["machine_scaling_after"]["speedup"])
    out["machine_scaling_speedup"] = ideal
    base = out["modes"]["1 process, 1 thread"]
    for m in out["modes"].values():
        m["speedup_vs_1_process_1_thread"] = m["frames_per_second"] / base["frames_per_second"]
        # work per frame relative to one process: 1 = no parallel overhead, so on idle cores
        # `workers` processes would run `workers * efficiency` times as fast
        m["cpu_efficiency_vs_1_process"] = base["cpu_seconds_per_frame"] / m["cpu_seconds_per_frame"]
        # wall speedup as a fraction of what the machine gave 2 processes on a CPU loop
        m["speedup_vs_machine_scaling"] = m["speedup_vs_1_process_1_thread"] / ideal
    return out


def summarize_generation(runs: list[dict]) -> dict:
    """Per mode, the median over repeated runs of frames/s and of the same-run ratios."""
    import statistics
    out = {k: runs[0][k] for k in ("size", "sequences", "frames_per_sequence", "reference_samples")}
    out["repeats"] = len(runs)
    out["runs"] = runs
    out["machine_scaling_speedup"] = statistics.median(r["machine_scaling_speedup"] for r in runs)
    out["modes"] = {}
    for mode in runs[0]["modes"]:
        rows = [r["modes"][mode] for r in runs]
        out["modes"][mode] = {
            k: statistics.median(x[k] for x in rows)
            for k in ("frames_per_second", "cpu_seconds_per_frame", "speedup_vs_1_process_1_thread",
                      "cpu_efficiency_vs_1_process", "speedup_vs_machine_scaling")}
        out["modes"][mode]["speedup_range"] = [min(x["speedup_vs_1_process_1_thread"] for x in rows),
                                               max(x["speedup_vs_1_process_1_thread"] for x in rows)]
    return out


def bench_bytes(size) -> dict:
    w, h = size
    base = dict(scenes=("orbit",), sequences=1, frames=2, width=w, height=h, reference_samples=1)
    out = {"size": f"{w}x{h}", "pixels": w * h}
    for name, extra in (("plain", {}), ("compress", {"compress": True}), ("lowres2", {"lowres": 2}),
                        ("lowres2+compress", {"lowres": 2, "compress": True})):
        s = _generate(DatasetSettings(**base, **extra), workers=1)
        out[name] = {"bytes_per_frame": s["bytes_per_frame"], "bytes_per_pixel": s["bytes_per_frame"] / (w * h)}
    d = _tmp()
    try:
        generate_dataset(d, DatasetSettings(**base), workers=1, progress=False)
        path = os.path.join(d, "orbit_0000.safetensors")
        raw = open(path, "rb").read()
        t0 = time.perf_counter()
        z = len(zlib.compress(raw, ZLIB_LEVEL))
        out["zlib1_of_plain"] = {"bytes_per_frame": z / 2, "bytes_per_pixel": z / 2 / (w * h),
                                 "compress_seconds_per_frame": (time.perf_counter() - t0) / 2}
    finally:
        shutil.rmtree(d, ignore_errors=True)
    for name in ("compress", "lowres2+compress", "zlib1_of_plain"):
        out[name]["ratio_to_plain"] = out[name]["bytes_per_frame"] / out["plain"]["bytes_per_frame"]
    return out


def bench_read(size, sequences, frames, epochs) -> dict:
    w, h = size
    d = _tmp()
    out = {"size": f"{w}x{h}", "window": 4, "layers": READ_LAYERS, "epochs": epochs}
    try:
        generate_dataset(d, DatasetSettings(scenes=("orbit",), sequences=sequences, frames=frames, width=w,
                                            height=h, reference_samples=1), workers=1, progress=False)
        files = [os.path.join(d, f) for f in sorted(os.listdir(d)) if f.endswith(".safetensors")]
        t0 = time.perf_counter()
        n = sum(len(open(f, "rb").read()) for f in files)
        out["plain_read_MB_per_s"] = n / 1e6 / (time.perf_counter() - t0)
        ds = SequenceDataset(d, window=4, layers=READ_LAYERS)
        out["windows_per_epoch"] = len(ds)
        for workers in (0, 2):
            loader = torch.utils.data.DataLoader(ds, batch_size=2, shuffle=True, num_workers=workers,
                                                 persistent_workers=workers > 0)
            nbytes = 0
            for _ in loader:  # warm-up epoch (workers start, page cache fills)
                pass
            t0 = time.perf_counter()
            count = 0
            for _ in range(epochs):
                for batch in loader:
                    count += len(batch["start"])
                    nbytes += sum(v.numel() * v.element_size() for k, v in batch.items()
                                  if k not in ("sequence", "start"))
            sec = time.perf_counter() - t0
            out[f"num_workers={workers}"] = {"windows_per_s": count / sec, "MB_per_s": nbytes / 1e6 / sec}
            print(f"  read, num_workers={workers}: {count / sec:.1f} windows/s, {nbytes / 1e6 / sec:.0f} MB/s",
                  flush=True)
            del loader
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return out


def bench_reference_noise(size, sample_counts) -> dict:
    w, h = size
    out = {"size": f"{w}x{h}", "scenes": {}}
    for name in ("orbit", "cornell"):
        scene = get_scene(name)
        r = Renderer(scene, threads=2)
        ((k, cam, gb),) = list(render_sequence(scene, 1, w, h, jitter=True, start=40, renderer=r))
        hit = gb.hit.expand(-1, 3, -1, -1)
        ao = 0.25 * r.scale
        rows = []
        for n in sample_counts:
            t0 = time.perf_counter()
            a = shade_frame(r, gb, scene.time(k), 1, 0, n, ao, 0.3)
            sec = time.perf_counter() - t0
            b = shade_frame(r, gb, scene.time(k), 2, 0, n, ao, 0.3)
            diff = (a["reference"] - b["reference"])[hit]
            noisy = (a["noisy"] - b["reference"])[hit]
            mean = float(b["reference"][hit].mean())
            rows.append({"reference_samples": n, "residual_rms": float(diff.pow(2).mean().sqrt()) / math.sqrt(2),
                         "one_sample_rms": float(noisy.pow(2).mean().sqrt()), "mean_shading": mean,
                         "shade_seconds": sec})
            print(f"  {name} R={n}: residual RMS {rows[-1]['residual_rms']:.4f} (mean shading {mean:.3f}); "
                  f"1-sample RMS {rows[-1]['one_sample_rms']:.4f}", flush=True)
        out["scenes"][name] = rows
    return out


def bench_memory(size, frame_counts) -> dict:
    w, h = size
    out = {"size": f"{w}x{h}", "runs": []}
    code = ("import json, resource, sys, tempfile\n"
            "from data_gen.dataset import DatasetSettings, generate_dataset\n"
            "d = tempfile.mkdtemp(prefix='tcbench-mem-')\n"
            "s = generate_dataset(d, DatasetSettings(scenes=('orbit',), sequences=1, frames=int(sys.argv[1]), "
            f"width={w}, height={h}, reference_samples=1), workers=1, threads=1, progress=False)\n"
            "import shutil; shutil.rmtree(d)\n"
            "print(json.dumps({'maxrss_MB': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "
            "'file_MB': s['bytes'] / 1e6}))\n")
    for t in frame_counts:
        r = subprocess.run([sys.executable, "-c", code, str(t)], check=True, capture_output=True, text=True)
        row = {"frames": t, **json.loads(r.stdout.strip().splitlines()[-1])}
        out["runs"].append(row)
        print(f"  memory, {t} frames: peak RSS {row['maxrss_MB']:.0f} MB, file {row['file_MB']:.0f} MB", flush=True)
    return out


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    g = result["generation"]
    names = list(g["modes"])
    fps = [g["modes"][n]["frames_per_second"] for n in names]
    a = ax[0, 0]
    bars = a.bar(range(len(names)), fps, color=["#777", "#999", "#3a7", "#37a"])
    for b, n in zip(bars, names):
        m = g["modes"][n]
        lo, hi = m["speedup_range"]
        a.text(b.get_x() + b.get_width() / 2, b.get_height(),
               f"{m['speedup_vs_1_process_1_thread']:.2f}x ({lo:.2f}-{hi:.2f})\n"
               f"CPU eff. {m['cpu_efficiency_vs_1_process']:.2f}",
               ha="center", va="bottom", fontsize=8)
    a.set_ylim(0, 1.25 * max(fps))
    a.set_xticks(range(len(names)), [n.replace(", ", ",\n") for n in names], fontsize=8)
    a.set_ylabel("frames / s")
    a.set_title(f"generation {g['size']}, {g['reference_samples']} ref. samples, median of {g['repeats']} "
                f"(machine: 2 procs = {g['machine_scaling_speedup']:.2f}x)", fontsize=10)
    b = result["bytes"]
    keys = ["plain", "compress", "lowres2", "lowres2+compress", "zlib1_of_plain"]
    a = ax[0, 1]
    a.bar(range(len(keys)), [b[k]["bytes_per_frame"] / 1e6 for k in keys], color="#a73")
    a.set_xticks(range(len(keys)), keys, fontsize=8)
    a.set_ylabel("MB / frame")
    a.set_title(f"dataset size per frame, {b['size']}")
    r = result["read"]
    a = ax[1, 0]
    labels = ["num_workers=0", "num_workers=2"]
    a.bar(range(2), [r[k]["MB_per_s"] for k in labels], color="#57a")
    a.axhline(r["plain_read_MB_per_s"], color="k", ls="--", label="plain read() of the files into new bytes")
    a.set_ylim(0, 1.15 * max(r[k]["MB_per_s"] for k in ("num_workers=0", "num_workers=2")))
    for i, k in enumerate(labels):
        a.text(i, r[k]["MB_per_s"], f"{r[k]['windows_per_s']:.0f} win/s", ha="center", va="bottom")
    a.set_xticks(range(2), labels)
    a.set_ylabel("MB / s of returned tensors")
    a.set_title(f"SequenceDataset read, window 4, {r['size']}")
    a.legend(fontsize=8)
    a = ax[1, 1]
    for name, rows in result["reference_noise"]["scenes"].items():
        n = [x["reference_samples"] for x in rows]
        a.loglog(n, [x["residual_rms"] / x["mean_shading"] for x in rows], "o-", label=f"{name} reference")
        a.axhline(rows[0]["one_sample_rms"] / rows[0]["mean_shading"], ls=":", lw=1,
                  color=a.lines[-1].get_color(), label=f"{name} 1 sample")
    a.set_xlabel("reference_samples (light samples and AO rays, each)")
    a.set_ylabel("RMS error / mean shading")
    a.set_title(f"reference residual noise, {result['reference_noise']['size']}")
    a.legend(fontsize=8)
    fig.suptitle("tcgen dataset (shared 2-core machine: timings noisy)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes, finishes in about a minute")
    p.add_argument("--reference-noise-only", action="store_true",
                   help="only the reference's residual noise (128x96), to results/dataset_reference_noise.json")
    args = p.parse_args(argv)
    q = args.quick
    if args.reference_noise_only:
        noise = bench_reference_noise((32, 24) if q else (128, 96), [16, 64] if q else [16, 64, 256])
        path = write_result("dataset_reference_noise", {"quick": q, "reference_noise": noise})
        print(f"wrote {path}")
        return 0
    result = {"quick": q, "machine": machine_info()}
    result["import_seconds"] = import_seconds()
    print(f"import data_gen.dataset in a fresh process: {result['import_seconds']:.1f} s", flush=True)
    print("generation", flush=True)
    runs = [bench_generation((320, 180) if q else (640, 360), 2 if q else 4, 2 if q else 4, 4 if q else 16)
            for _ in range(1 if q else GENERATION_REPEATS)]
    result["generation"] = summarize_generation(runs)
    print("bytes", flush=True)
    result["bytes"] = bench_bytes((320, 180) if q else (640, 360))
    for k in ("plain", "compress", "lowres2", "lowres2+compress", "zlib1_of_plain"):
        print(f"  {k:18s} {result['bytes'][k]['bytes_per_frame'] / 1e6:.2f} MB/frame "
              f"({result['bytes'][k]['bytes_per_pixel']:.1f} B/px)", flush=True)
    print("read", flush=True)
    result["read"] = bench_read((320, 180) if q else (640, 360), 2, 5 if q else 8, 1 if q else 3)
    print("reference noise", flush=True)
    result["reference_noise"] = bench_reference_noise((32, 24) if q else (128, 96),
                                                      [16, 64] if q else [16, 64, 256])
    if not q:
        print("memory", flush=True)
        result["memory"] = bench_memory((640, 360), [2, 8])
    name = "dataset_quick" if q else "dataset"
    path = write_result(name, result)
    plot(result, figure_path(name))
    print(f"wrote {path} and {figure_path(name)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
